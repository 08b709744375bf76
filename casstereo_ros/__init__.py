"""ROS 2 adapter for casstereo_core (node and tools are filled in by later issues)."""
