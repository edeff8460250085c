"""HTTP front end (FastAPI): routes, upload checks, idempotency, `pano3d serve` and
`pano3d submit`. See docs/service.md."""
