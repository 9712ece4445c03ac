"""schemas: the typed contracts between layers: job specs and states, the dataset manifest, HTTP and policy I/O."""
