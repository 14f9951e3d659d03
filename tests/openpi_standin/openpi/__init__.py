"""Stand-in for openpi in the tests (see ../README.md)."""
