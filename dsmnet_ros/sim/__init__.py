"""The LiDAR simulator (ROS-free): sensors, ray casting, objects and scenes, trajectories,
captures written as rosbag2 bags, and the model's training-set generators. See docs/SIMULATOR.md.

Modules: ``sensors`` (SensorModel, get_sensor), ``raycast`` (RayScene, scan), ``objects``
(make_object, load_mesh, OBJECT_NAMES), ``scenes`` (street scene), ``trajectories`` (HPMB
protocol, driving), ``capture`` (Capture, simulate_hpmb, simulate_vehicle), ``bagout``
(write_capture), ``datasets`` (generate_registration_set, generate_sampling_set), ``splits``
(TRAIN_SEEDS, EVAL_SEEDS).
"""
