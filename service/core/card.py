"""How a model card is checked: pydantic models whose fields carry the card's own messages.

The card's schema (`service.core.models.CardSchema`) and each block of it are pydantic models. A field
says what the card is told when it fails with `Says` in its annotation:

    window_n: Annotated[StrictInt, Field(ge=1), Says("window_n must be a positive integer, got {value!r}")]

`{value!r}` is the field's value as the card has it (not what pydantic made of it). A check that needs
words of its own (one field against another, a rule no type says) raises `refuse(message)`.

`check_card(schema, doc, source)` validates `doc` and turns the first failure into one `ModelError`
"SOURCE: message": missing required keys → "model card lacks a, b"; a `refuse` → its message; any other
failure → the `Says` of the deepest field on the failure's path that has one (a block's field may have
its own; a block's field without one fails with the block's message); with none, pydantic's path and
message. A check may also raise `ModelError` itself (it passes through pydantic unchanged): the card's
`imu` block is checked by `ImuProfile.from_card_block`, which names the file and the field.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from service.errors import ModelError

REFUSED = "card_refused"  # the pydantic error type of `refuse`
M = TypeVar("M", bound=BaseModel)


class Says:
    """What a card is told when this field fails (annotation metadata; pydantic ignores it).

    `message`: a `str.format` template of `value` (the field's value in the card), or a function of the
    value; `by_type`: other messages for some pydantic error types (e.g. `float_parsing=...`)."""

    __slots__ = ("by_type", "message")

    def __init__(self, message: str | Callable[[Any], str], **by_type: str | Callable[[Any], str]):
        self.message = message
        self.by_type = by_type

    def say(self, error_type: str, value: Any) -> str:
        m = self.by_type.get(error_type, self.message)
        return m(value) if callable(m) else m.format(value=value)

    def __repr__(self) -> str:
        return f"Says({self.message!r})"


def refuse(message: str) -> PydanticCustomError:
    """The error a card check raises (`raise refuse(...)`) to refuse the card in its own words."""
    return PydanticCustomError(REFUSED, "{message}", {"message": message})


def check_card(schema: type[M], doc: object, source: str) -> M:
    """`doc` validated as `schema`; `ModelError` "SOURCE: message" at the first failure (module docstring).
    The validation context carries `source` (for checks that raise `ModelError` themselves)."""
    if not isinstance(doc, dict):
        raise ModelError(f"{source}: the model card must be a JSON object")
    try:
        return schema.model_validate(doc, context={"source": source})
    except ValidationError as exc:
        raise ModelError(f"{source}: {_message(schema, exc.errors(), doc)}") from None


def _message(schema: type[BaseModel], errors: Sequence[Any], doc: dict) -> str:
    missing = [str(e["loc"][0]) for e in errors if e["type"] == "missing" and len(e["loc"]) == 1]
    if missing:
        return f"model card lacks {', '.join(missing)}"
    e = errors[0]
    if e["type"] == REFUSED:
        return str(e["ctx"]["message"])
    says, depth = _says(schema, e["loc"])
    if says is None:
        return f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
    return says.say(e["type"], _at(doc, e["loc"][:depth]))


def _says(model: type[BaseModel] | None, loc: Sequence[int | str]) -> tuple[Says | None, int]:
    """The `Says` of the deepest field along `loc` that has one, and its depth in `loc`."""
    found: tuple[Says | None, int] = (None, 0)
    for depth, key in enumerate(loc, start=1):
        info = _field(model, key) if model is not None else None
        if info is None:
            break
        says = next((m for m in info.metadata if isinstance(m, Says)), None)
        if says is not None:
            found = (says, depth)
        model = _model_in(info.annotation)
    return found


def _field(model: type[BaseModel], key: int | str) -> FieldInfo | None:
    """The field of `model` that the card's key `key` fills (by alias, else by name)."""
    return next((f for name, f in model.model_fields.items() if (f.alias or name) == key), None)


def _model_in(annotation: Any) -> type[BaseModel] | None:
    """The block model of a field's type (`Block`, `Block | None`), else None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return next((m for m in map(_model_in, typing.get_args(annotation)) if m is not None), None)
    return None


def _at(doc: Any, path: Sequence[int | str]) -> Any:
    """The value at `path` in the card (the path of a field, so every step is a key of an object)."""
    for key in path:
        doc = doc.get(key) if isinstance(doc, dict) else None
    return doc
