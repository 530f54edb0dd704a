"""FastAPI service: upload particle dumps, get strain fields back."""
