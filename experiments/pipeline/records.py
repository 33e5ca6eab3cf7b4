"""The base of the stages' typed results: a frozen dataclass that is a JSON object."""
from __future__ import annotations

from dataclasses import MISSING, dataclass, fields


@dataclass(frozen=True)
class StageResult:
    """A stage's result: its fields, in order, are the keys of the JSON object stored in the
    stage's ``stage.json`` (``to_json``), and read back on resume (``from_json``)."""

    def to_json(self) -> dict:
        """The fields as a dict, in declaration order (values as they are: ``write_json`` turns
        numpy into JSON types, inf/NaN into null)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_json(cls, data: dict):
        """The result from its stored JSON object (a key absent there reads as the field's
        default, or None); keys that are not fields are ignored."""
        def value(f):
            if f.name in data:
                return data[f.name]
            if f.default is not MISSING:
                return f.default
            return f.default_factory() if f.default_factory is not MISSING else None
        return cls(**{f.name: value(f) for f in fields(cls)})
