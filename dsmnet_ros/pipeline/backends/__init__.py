"""Refinement backends; each module registers one backend (see dsmnet_ros.pipeline.backend)."""
