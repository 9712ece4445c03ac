"""The versioned dataset store and what reads it: local and bucket backends, exports, the views
the dashboard draws, entropy and provenance. Imports tasks and sim's renderer, never planning."""
