"""The real-time core: fixed-rate loop, PID and cascade PID, filters, shared-memory handoff, failsafe."""
