"""Run folders: config and metrics files, sharded checkpoints, exports."""
