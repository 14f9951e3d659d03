"""Benchmarks: merge step, SigLIP, end-to-end pi0.5, scenes, experts; each `main` parses and runs one."""
