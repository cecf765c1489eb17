"""Frame -> objects -> shapes -> grasps, and replay of saved frames."""
