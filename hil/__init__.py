"""hil: automated experiments (sine sweeps, bench scenarios) against a real or virtual rig."""
