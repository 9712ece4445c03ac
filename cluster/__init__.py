"""Joining Ray: the embedded loopback instance or the cluster $RAY_ADDRESS names (used by the
generation workers and the distributed trainer alike)."""
