"""The GSDT tracking service: FastAPI app, inference worker, command-line tools and client."""
