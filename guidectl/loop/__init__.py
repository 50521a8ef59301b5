"""The real-time guide loop: clocks, modes, limits, faults and logging."""
