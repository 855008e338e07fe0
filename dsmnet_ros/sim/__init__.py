"""The LiDAR simulator (ROS-free): sensors, ray casting, objects and scenes, trajectories,
captures written as rosbag2 bags, and the model's training-set generators. See docs/SIMULATOR.md.

Modules: ``sensors`` (SensorModel, get_sensor), ``raycast`` (RayScene, scan), ``objects``
(make_object, load_mesh, OBJECT_NAMES), ``scenes`` (street, loop and corridor scenes),
``trajectories`` (HPMB protocol, driving, corridor walk), ``capture`` (Capture, simulate_hpmb,
simulate_vehicle, simulate_loop, simulate_corridor), ``bagout`` (write_capture), ``datasets``
(generate_registration_set, generate_sampling_set), ``splits`` (TRAIN_SEEDS, EVAL_SEEDS).
"""
