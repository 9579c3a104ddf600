"""The error contract in the OpenAPI document: every status a representative request of each
operation is answered with is documented for that operation as problem+json, and a 405 names
every method of its path in ``Allow``.

The requests, for every operation of the document: without a key (401); with a key and every id
unknown (404, or 422 where the body is checked first); with a key, the block's real ids and a
body that is not JSON (422, 400 or 415); and, for every path, each method it has no operation
for (405). A 405 belongs to no operation (it answers a method that has none), so it is
documented once, as the response ``MethodNotAllowed`` of the components.
"""

from __future__ import annotations

from typing import Any

from tests.api.conftest import Block, Env, assert_problem

METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")
UNKNOWN = "0" * 26  # a well-formed id (a ULID) that names nothing
PUBLIC = ("/healthz", "/readyz")
IDS = ("project_id", "camera_id", "image_id", "point_id", "observation_id", "job_id")


def _operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (path, method.upper(), op)
        for path, ops in doc["paths"].items()
        for method, op in ops.items()
        if method.upper() in METHODS
    ]


def _url(path: str, ids: dict[str, str]) -> str:
    for name, value in ids.items():
        path = path.replace("{" + name + "}", value)
    assert "{" not in path, path
    return path


def _documented(op: dict[str, Any], r: Any, where: str) -> int:
    """The answer's status is one of the operation's responses; an error is problem+json."""
    code = r.status_code
    responses = op["responses"]
    assert str(code) in responses, f"{where}: {code} is not documented ({sorted(responses)})"
    if code >= 400:
        assert_problem(r, code)
        content = responses[str(code)].get("content", {})
        assert "application/problem+json" in content, f"{where} {code}: {content}"
    return int(code)


def test_every_answered_status_is_documented(env: Env, block: Block) -> None:
    doc = env.client.get("/openapi.json").json()
    real = {
        "project_id": block.project_id,
        "camera_id": block.film_id,
        "image_id": next(iter(block.images.values()))["id"],
        "point_id": next(iter(block.points.values()))["id"],
        "observation_id": block.observations[0]["id"],
        "job_id": UNKNOWN,  # the block has no job
    }
    assert set(real) == set(IDS)
    unknown = dict.fromkeys(IDS, UNKNOWN)
    seen: dict[str, set[int]] = {"no key": set(), "unknown id": set(), "bad json": set()}
    for path, method, op in _operations(doc):
        where = f"{method} {path}"
        if path not in PUBLIC:
            r = env.client.request(method, _url(path, unknown))
            seen["no key"].add(_documented(op, r, f"{where} without a key"))
        if "{" in path:
            r = env.request(method, _url(path, unknown))
            code = _documented(op, r, f"{where} with unknown ids")
            seen["unknown id"].add(code)
            if "requestBody" not in op:
                assert code == 404, where
        if "requestBody" in op:
            r = env.request(
                method,
                _url(path, real),
                content=b'{"name": ',
                headers={"Content-Type": "application/json"},
            )
            code = _documented(op, r, f"{where} with a body that is not JSON")
            seen["bad json"].add(code)
            assert code in (400, 415, 422), (where, r.text)
    assert seen["no key"] == {401}, seen
    assert 404 in seen["unknown id"], seen
    assert 422 in seen["bad json"], seen
    assert env.get(block.base).json()["counts"]["images"] == 3  # nothing was changed


def test_405_is_documented_and_names_every_method_of_the_path(env: Env) -> None:
    doc = env.client.get("/openapi.json").json()
    documented = doc["components"]["responses"]["MethodNotAllowed"]
    assert "application/problem+json" in documented["content"], documented
    assert "Allow" in documented["headers"], documented
    shared = 0
    for path, ops in doc["paths"].items():
        allowed = {m.upper() for m in ops}
        shared += len(allowed) > 1
        url = _url(path, dict.fromkeys(IDS, UNKNOWN))
        for method in sorted(set(METHODS) - allowed):
            for r in (env.request(method, url, json={}), env.client.request(method, url)):
                assert_problem(r, 405)
                got = {m.strip() for m in r.headers["allow"].split(",")}
                assert got == allowed, f"{method} {path}: Allow {got} != {allowed}"
    assert shared >= 5  # paths with several operations, where Starlette named only one


def test_405_of_a_starlette_route_keeps_its_head(env: Env) -> None:
    r = env.client.post("/openapi.json")
    assert_problem(r, 405)
    assert r.headers["allow"] == "GET, HEAD"
    assert env.client.head("/openapi.json").status_code == 200
