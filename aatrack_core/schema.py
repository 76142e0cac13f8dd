"""Load the artifact definitions in ``schemas/`` and validate tables against them.

Writers call :func:`write_parquet` (validate, write under a temporary name,
rename); readers call :func:`read_parquet` (read, validate, name the file and
column that is wrong).
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import SchemaError
from .fsutil import tmp_name

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"

_TYPES = {
    "bool": pa.bool_(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float16": pa.float16(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "string": pa.string(),
}


def _arrow_type(spec: str) -> pa.DataType:
    """'float64' or 'list<float64>[3]' (fixed-size list)."""
    if spec.startswith("list<"):
        inner, _, rest = spec[5:].partition(">")
        size = int(rest.strip("[]")) if rest else -1
        return pa.list_(_TYPES[inner], size)
    return _TYPES[spec]


@dataclass(frozen=True)
class Column:
    name: str
    type: str
    unit: str = ""
    frame: str = ""
    description: str = ""
    nullable: bool = False
    allow_nan: bool = False
    """Float column whose NaN means 'not known' (flight data of a video without a flight log)."""
    min: float | None = None
    max: float | None = None
    exclusive_min: bool = False
    values: tuple = ()

    @property
    def arrow(self) -> pa.DataType:
        return _arrow_type(self.type)


@dataclass(frozen=True)
class Schema:
    name: str
    version: int
    kind: str
    file: str
    description: str
    columns: tuple[Column, ...] = ()
    fields: tuple[Column, ...] = ()
    meta: dict = field(default_factory=dict)

    @property
    def tag(self) -> str:
        return f"{self.name}/{self.version}"

    def arrow(self) -> pa.Schema:
        return pa.schema(
            [pa.field(c.name, c.arrow, nullable=c.nullable) for c in self.columns],
            metadata={"aatrack.schema": self.tag},
        )

    def column(self, name: str) -> Column:
        for c in self.columns:
            if c.name == name:
                return c
        raise KeyError(name)


@lru_cache(maxsize=None)
def load(name: str) -> Schema:
    path = SCHEMA_DIR / f"{name}.toml"
    if not path.exists():
        raise SchemaError(path, "no such schema")
    raw = tomllib.loads(path.read_text())
    cols = tuple(_col(c) for c in raw.pop("columns", []))
    flds = tuple(_col(c) for c in raw.pop("fields", []))
    known = {k: raw.pop(k) for k in ("name", "version", "kind", "file", "description") if k in raw}
    return Schema(columns=cols, fields=flds, meta=raw, **known)


def _col(c: dict) -> Column:
    c = dict(c)
    if "values" in c:
        c["values"] = tuple(c["values"])
    return Column(**c)


def all_schemas() -> list[Schema]:
    return [load(p.stem) for p in sorted(SCHEMA_DIR.glob("*.toml"))]


# ----------------------------------------------------------------------------- tables


def to_table(data: dict[str, Any] | pa.Table, schema: Schema, file="<memory>") -> pa.Table:
    """Build an Arrow table in the schema's column order and types."""
    if isinstance(data, pa.Table):
        data = {n: data.column(n) for n in data.column_names}
    missing = [c.name for c in schema.columns if c.name not in data]
    if missing:
        raise SchemaError(file, f"missing (schema {schema.tag})", column=missing[0])
    extra = [k for k in data if k not in {c.name for c in schema.columns}]
    if extra:
        raise SchemaError(file, f"not in schema {schema.tag}", column=extra[0])
    arrays = []
    for c in schema.columns:
        v = data[c.name]
        try:
            if isinstance(v, (pa.Array, pa.ChunkedArray)):
                arr = v.cast(c.arrow)
            elif isinstance(v, np.ndarray) and v.ndim == 2:
                flat = pa.array(v.reshape(-1), type=c.arrow.value_type)
                arr = pa.FixedSizeListArray.from_arrays(flat, v.shape[1])
            else:
                arr = pa.array(v, type=c.arrow)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError) as e:
            raise SchemaError(file, f"cannot be stored as {c.type}: {e}", column=c.name) from None
        arrays.append(arr)
    table = pa.Table.from_arrays(arrays, schema=schema.arrow())
    validate(table, schema, file)
    return table


def validate(table: pa.Table, schema: Schema, file="<memory>") -> None:
    """Raise :class:`SchemaError` naming the first column that breaks the schema."""
    names = table.column_names
    for c in schema.columns:
        if c.name not in names:
            raise SchemaError(file, f"missing (schema {schema.tag})", column=c.name)
        col = table.column(c.name)
        if col.type != c.arrow:
            raise SchemaError(file, f"has type {col.type}, schema {schema.tag} says {c.type}", column=c.name)
        if not c.nullable and col.null_count:
            raise SchemaError(file, f"{col.null_count} null value(s)", column=c.name)
        if len(col) == 0:
            continue
        if c.min is not None or c.max is not None or c.values:
            vals = col.combine_chunks()
            if pa.types.is_fixed_size_list(c.arrow):
                vals = vals.flatten()
            if c.values:
                bad = set(vals.to_pylist()) - set(c.values)
                if bad:
                    raise SchemaError(file, f"value {sorted(bad)[0]!r} not one of {list(c.values)}", column=c.name)
                continue
            arr = vals.to_numpy(zero_copy_only=False)
            if arr.dtype.kind == "f" and np.isnan(arr).any():
                if not c.allow_nan:
                    raise SchemaError(file, "NaN values", column=c.name)
                arr = arr[~np.isnan(arr)]
            if c.min is not None:
                low = arr <= c.min if c.exclusive_min else arr < c.min
                if low.any():
                    i = int(np.argmax(low))
                    op = ">" if c.exclusive_min else ">="
                    raise SchemaError(file, f"row {i}: {arr[i]} violates {op} {c.min}", column=c.name)
            if c.max is not None and (arr > c.max).any():
                i = int(np.argmax(arr > c.max))
                raise SchemaError(file, f"row {i}: {arr[i]} violates <= {c.max}", column=c.name)
    extra = [n for n in names if n not in {c.name for c in schema.columns}]
    if extra:
        raise SchemaError(file, f"not in schema {schema.tag}", column=extra[0])


def write_parquet(data: dict[str, Any] | pa.Table, schema_name: str, path: Path) -> Path:
    """Validate and write atomically (temporary name, fsync, rename)."""
    schema = load(schema_name)
    table = to_table(data, schema, path)
    tmp = tmp_name(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, tmp, compression="zstd")
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_parquet(path: Path, schema_name: str, columns: list[str] | None = None) -> pa.Table:
    """Read and validate; errors name the file and the column."""
    schema = load(schema_name)
    path = Path(path)
    if not path.exists():
        raise SchemaError(path, "missing (has the stage that writes it run?)")
    try:
        table = pq.read_table(path, columns=columns)
    except (pa.ArrowInvalid, OSError) as e:
        raise SchemaError(path, f"not a readable Parquet file ({e})") from None
    if columns is None:
        validate(table, schema, path)
    else:
        sub = Schema(schema.name, schema.version, schema.kind, schema.file, schema.description,
                     tuple(schema.column(c) for c in columns))
        validate(table, sub, path)
    return table


# ----------------------------------------------------------------------------- json


def validate_json(obj: dict, schema_name: str, file="<memory>") -> None:
    schema = load(schema_name)
    for f in schema.fields:
        if f.name not in obj:
            if f.nullable:
                continue
            raise SchemaError(file, f"missing key (schema {schema.tag})", column=f.name)
        v = obj[f.name]
        if v is None and f.nullable:
            continue
        ok = _json_type_ok(v, f.type)
        if not ok:
            raise SchemaError(file, f"expected {f.type}, got {type(v).__name__}", column=f.name)
        if f.min is not None and isinstance(v, (int, float)) and v < f.min:
            raise SchemaError(file, f"{v} violates >= {f.min}", column=f.name)
        if f.max is not None and isinstance(v, (int, float)) and v > f.max:
            raise SchemaError(file, f"{v} violates <= {f.max}", column=f.name)


def _json_type_ok(v, spec: str) -> bool:
    if spec.startswith("list<"):
        if not isinstance(v, list):
            return False
        if spec.startswith("list<object>"):
            return all(isinstance(x, dict) for x in v)
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            return False
        shape = spec.partition(">")[2]
        if shape:
            dims = tuple(int(x) for x in shape.strip("[]").split(","))
            return arr.shape == dims
        return True
    if spec in ("float64", "float32"):
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if spec.startswith("int"):
        return isinstance(v, int) and not isinstance(v, bool)
    if spec == "bool":
        return isinstance(v, bool)
    if spec == "string":
        return isinstance(v, str)
    if spec == "object":
        return isinstance(v, dict)
    return True


def write_json(obj: dict, schema_name: str, path: Path) -> Path:
    from .fsutil import atomic_write_text

    validate_json(obj, schema_name, path)
    obj = {"schema": load(schema_name).tag, **obj}
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")
    return path


def read_json(path: Path, schema_name: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise SchemaError(path, "missing (has the stage that writes it run?)")
    try:
        obj = json.loads(path.read_text())
    except ValueError as e:
        raise SchemaError(path, f"not valid JSON ({e})") from None
    validate_json(obj, schema_name, path)
    return obj
