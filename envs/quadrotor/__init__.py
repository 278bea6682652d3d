"""The quadrotor among spheres and ellipsoids: its env, configuration, scenes, observation."""
