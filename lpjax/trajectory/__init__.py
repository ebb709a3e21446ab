"""Trajectory transcription: B-splines, SE(3) kinematics, the planning NLP."""
