"""Generated: proto package insight.v1 (messages help_pb2, stubs help_pb2_grpc)."""
