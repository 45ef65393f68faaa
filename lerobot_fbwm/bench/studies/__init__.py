"""The bench's research studies."""
