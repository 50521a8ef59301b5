"""firmware_sim: the virtual rig -- a simulated 1968 web-guiding test machine that speaks
the guidectl rig protocol from another process. Its physics comes from guidectl.physics."""
