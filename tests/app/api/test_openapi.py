"""The OpenAPI document is the API's contract: ``app.openapi()`` of a real app (``market_client``)
must validate as OpenAPI 3.1, and every operation in it (whoever added it) must have

- a ``summary``, at least one tag, and an ``operationId`` that is a readable name of its
  own (unique; not FastAPI's generated ``<function>_<path>_<method>``);
- typed parameters, request bodies and responses: a JSON body references a component schema
  or has a typed schema (no ``{}`` anywhere in it); a body that is not JSON (CSV, an event
  stream, Prometheus text) documents its media type and a schema for it; an optional request
  body is ``required: false``, not also nullable, and a JSON response is no union of objects
  without a discriminator (both generate clients that go wrong);
- examples: every request body and every JSON success response has one, on the media type
  or derivable from the schemas' own ``examples``, and each example fits its schema;
- its error responses: every 4xx as RFC 9457 ``application/problem+json`` (with an example
  that fits the problem schema); 401 and 429 where the operation needs a token, 422 where it
  takes parameters or a body, 413 where it takes a body, 404 where its path names a
  resource.

Each test checks every operation and lists every failure as ``METHOD /path: what``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from market_api import market_client
from openapi_schema_validator import OAS31Validator, oas31_format_checker
from openapi_spec_validator import OpenAPIV31SpecValidator, validate

PROBLEM = "application/problem+json"
METHODS = ("get", "put", "post", "delete", "patch", "head", "options", "trace")
# A readable name: snake_case or camelCase, without FastAPI's path-and-method tail.
OPERATION_ID = re.compile(r"^[a-z][a-zA-Z0-9]*(_[a-z0-9]+)*$")
NONE = object()  # "no example can be derived" (null is an example)


@pytest.fixture(scope="module")
def spec(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    with market_client(tmp_path_factory.mktemp("openapi")) as m:
        return m.app.openapi()


def operations(spec: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in spec["paths"].items():
        for method, op in item.items():
            if method in METHODS:
                yield method.upper(), path, op


def resolve(spec: dict[str, Any], schema: Any) -> Any:
    """Follow ``$ref`` (to ``#/components/...``) until a schema that is not one."""
    seen = set()
    while isinstance(schema, dict) and "$ref" in schema:
        ref = schema["$ref"]
        assert ref.startswith("#/") and ref not in seen, ref
        seen.add(ref)
        node: Any = spec
        for part in ref[2:].split("/"):
            node = node[part.replace("~1", "/").replace("~0", "~")]
        schema = node
    return schema


def is_json(media_type: str) -> bool:
    base = media_type.split(";")[0].strip()
    return base == "application/json" or base.endswith("+json")


def untyped(spec: dict[str, Any], schema: Any, where: str = "", seen: set[str] | None = None
            ) -> list[str]:
    """Where in ``schema`` (and the components it references) a schema says nothing: ``{}``,
    or one with no type, reference, composition, const or enum."""
    seen = set() if seen is None else seen
    if isinstance(schema, bool):
        return []  # additionalProperties: true / false
    if not isinstance(schema, dict):
        return [f"{where or '/'}: not a schema"]
    if "$ref" in schema:
        if schema["$ref"] in seen:
            return []
        seen.add(schema["$ref"])
        return untyped(spec, resolve(spec, schema), schema["$ref"], seen)
    bad = []
    if not {"type", "anyOf", "oneOf", "allOf", "const", "enum"} & set(schema):
        bad.append(f"{where or '/'}: untyped schema {schema}")
    for key in ("anyOf", "oneOf", "allOf", "prefixItems"):
        for k, sub in enumerate(schema.get(key, [])):
            bad += untyped(spec, sub, f"{where}/{key}/{k}", seen)
    for name, sub in schema.get("properties", {}).items():
        bad += untyped(spec, sub, f"{where}/{name}", seen)
    for key in ("items", "additionalProperties", "contentSchema"):
        if key in schema:
            bad += untyped(spec, schema[key], f"{where}/{key}", seen)
    return bad


def derive_example(spec: dict[str, Any], schema: Any, depth: int = 0) -> Any:
    """An example of ``schema``: its own (``example``, ``examples``, ``const``, ``default``,
    the first ``enum`` value), else one built from its parts (objects from their
    properties, arrays from their items, unions from their first alternative that has one);
    ``NONE`` when there is none."""
    if depth > 20 or not isinstance(schema, dict):
        return NONE
    if "$ref" in schema:
        return derive_example(spec, resolve(spec, schema), depth + 1)
    if "example" in schema:
        return schema["example"]
    if schema.get("examples"):
        return schema["examples"][0]
    for key in ("const", "default"):
        if key in schema:
            return schema[key]
    if schema.get("enum"):
        return schema["enum"][0]
    for key in ("oneOf", "anyOf"):
        if key in schema:
            alternatives = [derive_example(spec, s, depth + 1) for s in schema[key]
                            if s.get("type") != "null"]
            found = [a for a in alternatives if a is not NONE]
            if found:
                return found[0]
            return None if any(s.get("type") == "null" for s in schema[key]) else NONE
    if len(schema.get("allOf", [])) == 1:
        return derive_example(spec, schema["allOf"][0], depth + 1)
    kind = schema.get("type")
    if kind == "null":
        return None
    if kind == "object" and "properties" in schema:
        out = {}
        for name, sub in schema["properties"].items():
            value = derive_example(spec, sub, depth + 1)
            if value is NONE and name in schema.get("required", []):
                return NONE
            if value is not NONE:
                out[name] = value
        return out
    if kind == "array" and "items" in schema:
        item = derive_example(spec, schema["items"], depth + 1)
        return NONE if item is NONE else [item]
    return NONE


def misfit(spec: dict[str, Any], schema: dict[str, Any], example: Any) -> str | None:
    """Why ``example`` does not fit ``schema`` (JSON Schema 2020-12, OpenAPI 3.1 formats);
    None if it does. References resolve against the document's components."""
    root = {"allOf": [schema], "components": spec.get("components", {})}
    errors = sorted(OAS31Validator(root, format_checker=oas31_format_checker)
                    .iter_errors(example), key=lambda e: list(e.absolute_path))
    if not errors:
        return None
    e = errors[0]
    return f"{'/' + '/'.join(map(str, e.absolute_path))}: {e.message[:200]}"


def media_examples(spec: dict[str, Any], media: dict[str, Any]) -> list[tuple[str, Any]]:
    """The examples of a media type (its ``example`` and named ``examples``), else the one
    derived from its schema; [] when there is none."""
    out = []
    if "example" in media:
        out.append(("example", media["example"]))
    for name, ex in (media.get("examples") or {}).items():
        ex = resolve(spec, ex)
        if "value" in ex:
            out.append((f"examples/{name}", ex["value"]))
    if not out and "schema" in media:
        derived = derive_example(spec, media["schema"])
        if derived is not NONE:
            out.append(("derived from the schema", derived))
    return out


def check_body(spec: dict[str, Any], content: dict[str, Any], what: str,
               need_example: bool) -> list[str]:
    """A request or response body: JSON ones typed (and with examples that fit), others
    with their media type and a schema for it."""
    bad = []
    if not content:
        return [f"{what}: no media type"]
    for media_type, media in content.items():
        schema = media.get("schema")
        if not is_json(media_type):
            stream = media.get("itemSchema")
            if not (schema or stream) or untyped(spec, schema or stream):
                bad.append(f"{what} {media_type}: no schema for it")
            continue
        if schema is None or schema == {}:
            bad.append(f"{what} {media_type}: untyped (schema {schema})")
            continue
        bad += [f"{what} {media_type} {u}" for u in untyped(spec, schema)]
        examples = media_examples(spec, media)
        if need_example and not examples:
            bad.append(f"{what} {media_type}: no example (none on the media type, and "
                       "none derivable from the schemas' examples)")
        for name, ex in examples:
            why = misfit(spec, schema, ex)
            if why:
                bad.append(f"{what} {media_type} {name} does not fit its schema: {why}")
    return bad


def allows_null(schema: Any) -> bool:
    if not isinstance(schema, dict):
        return False
    kind = schema.get("type")
    return kind == "null" or (isinstance(kind, list) and "null" in kind) or any(
        allows_null(s) for key in ("anyOf", "oneOf") for s in schema.get(key, []))


def ambiguous_union(spec: dict[str, Any], schema: Any) -> bool:
    """A union of two or more object schemas with no discriminator: a generated client
    parses a response as the first alternative that fits, which may be the wrong one."""
    if not isinstance(schema, dict):
        return False
    schema = resolve(spec, schema) if "$ref" in schema else schema
    for key in ("anyOf", "oneOf"):
        objects = [s for s in schema.get(key, [])
                   if resolve(spec, s).get("type") == "object" or "properties" in
                   resolve(spec, s)]
        if len(objects) > 1 and "discriminator" not in schema:
            return True
    return False


def report(bad: list[str]) -> str:
    return f"{len(bad)} problem(s):\n" + "\n".join(bad)


# --------------------------------------------------------------------------- the tests


def test_the_document_validates_as_openapi_3_1(spec: dict[str, Any]) -> None:
    assert spec["openapi"].startswith("3.1")
    errors = [f"{list(e.absolute_path)}: {e.message[:300]}"
              for e in OpenAPIV31SpecValidator(spec).iter_errors()]
    assert not errors, report(errors)
    validate(spec)  # the shortcut, which picks the validator by the document's version


def test_the_document_has_every_operation_of_the_market(spec: dict[str, Any]) -> None:
    """The checks below cover every operation: these at least (more may be added)."""
    ops = {(m, p) for m, p, _ in operations(spec)}
    for op in [("POST", "/v1/auth/token"), ("POST", "/v1/participants"),
               ("POST", "/v1/bids"), ("POST", "/v1/runs"), ("GET", "/v1/runs/{run_id}"),
               ("GET", "/v1/prices"), ("GET", "/v1/dispatch"), ("GET", "/v1/settlements"),
               ("GET", "/healthz")]:
        assert op in ops
    assert len(ops) >= 31


def test_every_operation_has_a_summary_tags_and_a_readable_unique_operation_id(
        spec: dict[str, Any]) -> None:
    bad, ids = [], {}
    for method, path, op in operations(spec):
        where = f"{method} {path}"
        if not (op.get("summary") or "").strip():
            bad.append(f"{where}: no summary")
        if not op.get("tags") or not all(isinstance(t, str) and t for t in op["tags"]):
            bad.append(f"{where}: no tags")
        oid = op.get("operationId")
        if not oid:
            bad.append(f"{where}: no operationId")
            continue
        fastapi_tail = re.sub(r"\W", "_", path) + "_" + method.lower()
        if not OPERATION_ID.match(oid) or len(oid) > 48:
            bad.append(f"{where}: operationId {oid!r} is not a readable name")
        elif oid.endswith(fastapi_tail) or oid.endswith("_" + method.lower()):
            bad.append(f"{where}: operationId {oid!r} is FastAPI's generated one (set "
                       "operation_id=)")
        if oid in ids:
            bad.append(f"{where}: operationId {oid!r} also names {ids[oid]}")
        ids[oid] = where
    assert not bad, report(bad)


def test_every_parameter_and_request_body_is_typed_and_every_body_has_an_example(
        spec: dict[str, Any]) -> None:
    bad = []
    for method, path, op in operations(spec):
        where = f"{method} {path}"
        for p in op.get("parameters", []):
            p = resolve(spec, p)
            name = f"{where}: parameter {p.get('in')} {p.get('name')}"
            if "schema" not in p and "content" not in p:
                bad.append(f"{name}: no schema")
            elif "schema" in p:
                bad += [f"{name} {u}" for u in untyped(spec, p["schema"])]
        if "requestBody" in op:
            body = resolve(spec, op["requestBody"])
            bad += check_body(spec, body.get("content", {}), f"{where}: request body",
                              need_example=True)
            # Optional is ``required: false``; a null alternative as well makes generated
            # clients send their "unset" marker as the body when it is left out.
            for media_type, media in body.get("content", {}).items():
                if not body.get("required") and allows_null(media.get("schema")):
                    bad.append(f"{where}: request body {media_type}: optional and nullable "
                               "(document the model alone; required: false says optional)")
    assert not bad, report(bad)


def test_every_success_response_is_typed_and_has_an_example(spec: dict[str, Any]) -> None:
    bad = []
    for method, path, op in operations(spec):
        where = f"{method} {path}"
        ok = {c: r for c, r in op.get("responses", {}).items() if str(c).startswith("2")}
        if not ok:
            bad.append(f"{where}: no success response")
        for code, r in ok.items():
            r = resolve(spec, r)
            if code == "204":
                if r.get("content"):
                    bad.append(f"{where}: 204 with a body")
                continue
            bad += check_body(spec, r.get("content", {}), f"{where}: {code}",
                              need_example=True)
            for media_type, media in r.get("content", {}).items():
                if is_json(media_type) and ambiguous_union(spec, media.get("schema")):
                    bad.append(f"{where}: {code} {media_type}: a union of objects without "
                               "a discriminator")
    assert not bad, report(bad)


def test_every_error_response_is_a_problem_and_the_expected_ones_are_documented(
        spec: dict[str, Any]) -> None:
    bad = []
    for method, path, op in operations(spec):
        where = f"{method} {path}"
        responses = {str(c): resolve(spec, r) for c, r in op.get("responses", {}).items()}
        for code, r in responses.items():
            if not code.startswith("4"):
                continue
            content = r.get("content", {})
            if set(content) != {PROBLEM}:
                bad.append(f"{where}: {code} is {sorted(content)}, not only {PROBLEM}")
            if PROBLEM not in content:
                continue
            schema = resolve(spec, content[PROBLEM].get("schema", {}))
            if not {"type", "title", "status", "detail"} <= set(schema.get("required", [])):
                bad.append(f"{where}: {code}: the problem schema does not require type, "
                           "title, status and detail")
            bad += check_body(spec, content, f"{where}: {code}", need_example=True)
            for name, ex in media_examples(spec, content[PROBLEM]):
                if isinstance(ex, dict) and ex.get("status") != int(code):
                    bad.append(f"{where}: {code} {name} has status {ex.get('status')}")
        need = set()
        if op.get("security"):
            need |= {"401", "429"}
        if op.get("parameters") or "requestBody" in op:
            need.add("422")
        if "requestBody" in op:
            need.add("413")
        if re.search(r"\{[^}]+\}", path):
            need.add("404")
        missing = sorted(need - set(responses))
        if missing:
            bad.append(f"{where}: error responses {missing} are not documented")
    assert not bad, report(bad)


def test_the_example_deriver_and_checker_work() -> None:
    """The helpers above catch what they should (so the tests cannot pass vacuously)."""
    doc = {"components": {"schemas": {"A": {
        "type": "object", "properties": {"x": {"type": "integer", "examples": [3]},
                                         "y": {"anyOf": [{"type": "string"},
                                                         {"type": "null"}]}},
        "required": ["x"]}}}}
    ref = {"$ref": "#/components/schemas/A"}
    assert derive_example(doc, {"type": "array", "items": ref}) == [{"x": 3, "y": None}]
    assert derive_example(doc, {"type": "object", "properties": {"z": {"type": "number"}},
                                "required": ["z"]}) is NONE
    assert misfit(doc, ref, {"x": 3}) is None
    assert misfit(doc, ref, {"x": "3"}) is not None
    assert misfit(doc, {"type": "string", "format": "date-time"}, "yesterday") is not None
    assert untyped(doc, {"type": "object", "properties": {"q": {}}}) != []
    assert untyped(doc, ref) == []
    assert allows_null({"anyOf": [ref, {"type": "null"}]}) and not allows_null(ref)
    assert ambiguous_union(doc, {"oneOf": [ref, {"type": "object", "properties": {}}]})
