"""shellpga.api: wire contracts (pydantic v2 models, the gRPC .proto). Filled by the service issue."""
