"""Simulation: LIBERO's task files, MJX scenes, batched environments, goal predicates, experts, cameras."""
