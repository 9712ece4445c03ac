"""schemas: arrives with its own issue; see README."""
