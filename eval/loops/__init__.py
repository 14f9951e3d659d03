"""Evaluation loops: closed-loop episodes in the scenes."""
