"""swarm_sitl."""
