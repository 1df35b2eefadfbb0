"""The web demo: a small standard-library HTTP server (server.py) and its one page (index.html)."""
