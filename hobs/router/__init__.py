"""``hobs router``: a Zenoh router that joins subnets of one swarm."""
