"""deploy: the policy server (REST and msgpack WebSocket) and its client (docs/policy_server.md)."""
