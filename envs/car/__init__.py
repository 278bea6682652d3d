"""The Ackermann car among circles and ellipses: its env, configuration, scenes, observation."""
