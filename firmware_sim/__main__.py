"""``python -m firmware_sim`` runs the virtual rig (same as ``firmware-sim``)."""

from firmware_sim.cli import main

raise SystemExit(main())
