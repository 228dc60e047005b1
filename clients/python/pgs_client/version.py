VERSION = "0.1.0"
"""The client's version (its pyproject.toml reads it from here), sent in its User-Agent."""
