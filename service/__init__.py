"""shellpga.service: the FastAPI app, gRPC server, jobs and stores. Filled by the service issue."""
