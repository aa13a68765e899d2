"""The OpenAPI document in the form client generators consume (openapi-python-client,
openapi-generator, ...), without changing what the API accepts or answers.

Rules applied to the whole document, so that fields and routes added later follow them:

- A ``default`` only on a property with a scalar type and a scalar value. Generators refuse a
  default on a union or a model (openapi-python-client drops the whole schema and every
  operation using it: "ModelProperty cannot have a default value"), so such a default moves into
  the property's description; the server applies it as before when the property is omitted.
- An optional request body is the plain model, not ``anyOf: [model, null]``: generated clients
  then send no body when none is given (with the union they serialised their "unset" marker).
  The server still takes a missing body, ``null`` or ``{}`` alike.
- Every operation that takes a key declares the refusals every such request can meet, 429
  (rate limit) and 503 (overloaded, database unavailable), as problem+json, so generated
  clients have an error model for them.
- Every operation that takes a key names the roles it accepts (``x-roles``, and a last line of
  its description), from the one table in ``app.api.roles``.
- Each operationId is the route function's name (``create_key``), so generated methods are named
  by it rather than by FastAPI's path-derived id; FastAPI warns about a duplicate.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute

from app.api.problems import MEDIA_TYPE
from app.api.roles import ENDPOINT_ROLES, roles_line

__all__ = [
    "OPTIONAL_BODY_NOTE",
    "install_client_openapi",
    "misplaced_defaults",
    "operation_id",
]

_SCALAR_TYPES = frozenset({"string", "integer", "number", "boolean"})
_PROBLEM_REF = "#/components/schemas/Problem"
_REFUSALS = {
    "429": "Rate limit of the key exceeded (code: rate_limited); retry after Retry-After seconds.",
    "503": "Overloaded or database unavailable (codes: overloaded, database_unavailable); retry "
    "after Retry-After seconds.",
}
OPTIONAL_BODY_NOTE = "Optional: no body (or JSON null) means the same as {}."


def operation_id(route: APIRoute) -> str:
    """The route function's name (``create_experiment``), so generated methods are named by it."""
    return route.name


def _server_default_note(default: Any) -> str:
    return f"Default when omitted (applied by the server): `{json.dumps(default, sort_keys=True)}`."


def _scalar_default(schema: dict[str, Any]) -> bool:
    return schema.get("type") in _SCALAR_TYPES and not isinstance(schema["default"], dict | list)


def _pointer(key: object) -> str:
    return str(key).replace("~", "~0").replace("/", "~1")


def _property_schemas(node: Any, where: str) -> Iterator[tuple[str, dict[str, Any]]]:
    """Every schema reachable from ``node`` that is the value of a property or a parameter, with
    its JSON pointer."""
    if isinstance(node, dict):
        props = node.get("properties")
        if isinstance(props, dict):
            for name, prop in props.items():
                if isinstance(prop, dict):
                    yield f"{where}/properties/{_pointer(name)}", prop
        if "in" in node and "name" in node and isinstance(node.get("schema"), dict):  # a parameter
            yield f"{where}/schema", node["schema"]
        for key, value in node.items():
            yield from _property_schemas(value, f"{where}/{_pointer(key)}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _property_schemas(value, f"{where}/{i}")


def misplaced_defaults(doc: dict[str, Any]) -> list[str]:
    """Where the document has a default that is not a scalar on a scalar-typed property."""
    return [where for where, schema in _property_schemas(doc, "#")
            if "default" in schema and not _scalar_default(schema)]


def _move_defaults(doc: dict[str, Any]) -> None:
    for _, schema in list(_property_schemas(doc, "#")):
        if "default" in schema and not _scalar_default(schema):
            default = schema.pop("default")
            if default is not None:  # an omitted optional property is null anyway
                note = _server_default_note(default)
                schema["description"] = f"{schema['description']} {note}" if schema.get("description") else note


def _plain_optional_bodies(doc: dict[str, Any]) -> None:
    schemas = doc.get("components", {}).get("schemas", {})
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            body = op.get("requestBody")
            if not body or body.get("required"):
                continue
            for media in body.get("content", {}).values():
                variants = media.get("schema", {}).get("anyOf", [])
                refs = [v for v in variants if "$ref" in v]
                if len(variants) != 2 or len(refs) != 1 or {"type": "null"} not in variants:
                    continue
                model = schemas.get(refs[0]["$ref"].rsplit("/", 1)[-1], {})
                if model.get("required"):  # {} would not be a valid body: keep the union
                    continue
                media["schema"] = refs[0]
                body["description"] = OPTIONAL_BODY_NOTE


def _declare_refusals(doc: dict[str, Any]) -> None:
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            if not op.get("security"):
                continue
            for status, description in _REFUSALS.items():
                op["responses"].setdefault(
                    status,
                    {"description": description, "content": {MEDIA_TYPE: {"schema": {"$ref": _PROBLEM_REF}}}},
                )


def _declare_roles(doc: dict[str, Any]) -> None:
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            roles = ENDPOINT_ROLES.get(op.get("operationId", ""))
            if roles is None:
                continue
            op["x-roles"] = list(roles)
            line = roles_line(op["operationId"])
            op["description"] = f"{op['description']}\n\n{line}" if op.get("description") else line


def install_client_openapi(app: FastAPI) -> None:
    """Apply the rules above to the app's document (after the other document hooks)."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = base()
        _move_defaults(doc)
        _plain_optional_bodies(doc)
        _declare_refusals(doc)
        _declare_roles(doc)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]
