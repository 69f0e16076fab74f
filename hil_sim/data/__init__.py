"""Data shipped with the simulator: the vehicles DBC and the feature mappings for it."""
