"""The REST API (API.md): ``create_app(settings)`` builds the FastAPI application."""

from .app import create_app

__all__ = ["create_app"]
