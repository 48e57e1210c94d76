"""Generated gRPC stubs of api/shellpga.proto (scripts/generate_grpc.py)."""
