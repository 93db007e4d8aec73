"""Simulator: camera, ray casting, agent motion, the exploration environment."""
