"""The operator's shell: command line, console, mission execution. Imports planning and mavlink_bridge."""
