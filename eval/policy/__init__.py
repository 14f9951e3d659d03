"""Policies and training: the pi0.5-style agent, its training loop, the video answer model."""
