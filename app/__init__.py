"""HTTP layer of barkid: FastAPI routes, settings and the `barkid` command line."""
