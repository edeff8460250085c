"""The web page's own files (HTML, scripts, styles), served by api.routes.web."""
