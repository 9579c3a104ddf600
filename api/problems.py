"""Errors as RFC 9457 ``application/problem+json`` (API.md "Errors").

Every exception a request can raise ends here: the service's errors with their status, request
validation as 422 naming each field, HTTP errors (404 route, 405) with their own status, and
anything else as a logged 500 problem (a bug, never an answer to bad input).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match
from starlette.types import Scope

from service.errors import ServiceError

log = logging.getLogger("aerotri.api")

PROBLEM = "application/problem+json"
TYPE_BASE = "https://aerotri.dev/problems/"


def problem(
    status: int,
    title: str,
    detail: str,
    slug: str,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": TYPE_BASE + slug,
        "title": title,
        "status": status,
        "detail": detail,
    }
    if errors:
        body["errors"] = jsonable_encoder(errors)
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def problem_of(exc: ServiceError) -> JSONResponse:
    """The problem of a service error (401 with ``WWW-Authenticate: Bearer``)."""
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
    return problem(exc.status, exc.title, exc.detail, exc.slug, exc.errors, headers)


class BodyRefused(HTTPException):
    """A body refused while it streams (api/gate.py): past its size limit, or JSON that is not
    UTF-8. An HTTPException, so that FastAPI's own body parsing lets it through (it answers
    any other error of reading a body 400); answered as its service ``error``."""

    def __init__(self, error: ServiceError) -> None:
        super().__init__(status_code=error.status, detail=error.detail)
        self.error = error


def _loc_text(loc: Any) -> str:
    return ".".join(str(x) for x in loc if x not in ("body",)) or "body"


def validation_errors(errors: Any) -> tuple[str, list[dict[str, Any]]]:
    items = []
    for e in errors:
        loc = list(e.get("loc", ()))
        msg = str(e.get("msg", "invalid"))
        if e.get("type") == "json_invalid":
            ctx = e.get("ctx") or {}
            msg = f"the body is not valid JSON ({ctx.get('error', msg)})"
        items.append({"loc": loc, "msg": msg})
    first = items[0] if items else {"loc": ["body"], "msg": "invalid"}
    more = f" (and {len(items) - 1} more)" if len(items) > 1 else ""
    return f"{_loc_text(first['loc'])}: {first['msg']}{more}", items


def allowed_methods(routes: Sequence[BaseRoute], scope: Scope) -> str:
    """The ``Allow`` header of a 405 (RFC 9110 section 15.5.6): every method of every route
    whose path matches. Starlette's router hands a wrong method to the first route of the path,
    which names only its own methods; here the routes of one path are one per method. The
    methods are the routes' own: HEAD where a route has it (Starlette's, e.g. /openapi.json;
    FastAPI's routes answer no HEAD), no OPTIONS (the app has no handler for it)."""
    methods: set[str] = set()
    for route in routes:
        if route.matches(scope)[0] is not Match.NONE:
            methods |= getattr(route, "methods", None) or set()
    return ", ".join(sorted(methods))


def install(app: FastAPI, routes: Sequence[BaseRoute]) -> None:
    """The exception handlers; ``routes`` are every route of the app (those of the included
    routers, which FastAPI's router holds wrapped) for the ``Allow`` header of a 405."""
    routes = list(routes)

    @app.exception_handler(ServiceError)
    async def service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        return problem_of(exc)

    @app.exception_handler(BodyRefused)
    async def body_refused(_request: Request, exc: BodyRefused) -> JSONResponse:
        return problem_of(exc.error)

    @app.exception_handler(RequestValidationError)
    async def request_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # A JSON body sent under another Content-Type reaches the model as bytes: say 415.
        media = request.headers.get("content-type", "").split(";")[0].strip().lower()
        body_error = any(tuple(e.get("loc", ()))[:1] == ("body",) for e in exc.errors())
        if body_error and media and media != "application/json" and not media.endswith("+json"):
            return problem(
                415,
                "Unsupported media type",
                f"Content-Type {media!r}: send application/json",
                "unsupported-media-type",
            )
        detail, items = validation_errors(exc.errors())
        return problem(422, "Invalid input", detail, "invalid-input", items)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        titles = {
            400: "Bad request",
            404: "Not found",
            405: "Method not allowed",
            413: "Payload too large",
        }
        detail = str(exc.detail)
        cause = exc.__cause__
        if exc.status_code == 400 and cause is not None:
            # FastAPI's own body parsing failed, not on bad JSON (a 422) but e.g. on JSON nested
            # deeper than Python's recursion limit: say what failed.
            detail = f"body: cannot be parsed ({type(cause).__name__}: {cause})"
        headers = getattr(exc, "headers", None)
        if exc.status_code == 405:
            headers = {**(headers or {}), "Allow": allowed_methods(routes, request.scope)}
        return problem(
            exc.status_code,
            titles.get(exc.status_code, "Error"),
            detail,
            f"http-{exc.status_code}",
            headers=headers,
        )

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem(
            500,
            "Internal server error",
            f"{type(exc).__name__}: the server failed on this request; it has been logged",
            "internal",
        )
