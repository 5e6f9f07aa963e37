"""Presentation: figures and the markdown/HTML reports of results folders. Called by the CLI, never by computation."""
