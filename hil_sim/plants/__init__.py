"""Physical plants of the HIL simulator (pure numpy, deterministic, fixed-step)."""
