"""HTTP routes: strain computation, metadata (formats, methods, health) and the web page."""
