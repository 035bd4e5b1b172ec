"""Generated: proto package insight."""
