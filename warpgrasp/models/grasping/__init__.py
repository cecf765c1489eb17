"""Gripper geometry, demonstrations, interaction warping of grasps, and collision checks."""
