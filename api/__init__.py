"""HTTP front end (FastAPI): routes, schemas, auth, upload validation. Arrives with the service issue."""
