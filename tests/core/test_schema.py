import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from aatrack_core import schema
from aatrack_core.errors import SchemaError


def _dets(n=3):
    return {"det_id": np.arange(n, dtype=np.int32), "frame": [0] * n, "class_id": [1] * n, "class_name": ["Car"] * n,
            "x": [1.0] * n, "y": [2.0] * n, "w": [3.0] * n, "h": [4.0] * n,
            "hint_id": np.full(n, -1, np.int32)}


def test_every_schema_loads_and_documents_units():
    names = {s.name for s in schema.all_schemas()}
    assert {"frames", "detections", "ingest_report"} <= names
    for s in schema.all_schemas():
        assert s.version >= 1 and s.description
        if s.kind == "parquet":
            assert s.columns and s.arrow().metadata[b"aatrack.schema"] == s.tag.encode()


def test_roundtrip(tmp_path):
    p = schema.write_parquet(_dets(), "detections", tmp_path / "d.parquet")
    t = schema.read_parquet(p, "detections")
    assert t.num_rows == 3 and t.schema.field("x").type == pa.float32()


@pytest.mark.parametrize("mutate,column,msg", [
    (lambda d: d.pop("w"), "w", "missing"),
    (lambda d: d.__setitem__("w", [3.0, 0.0, 1.0]), "w", "row 1: 0.0 violates > 0.0"),
    (lambda d: d.__setitem__("x", [-1.0, 0.0, 1.0]), "x", "violates >= 0.0"),
    (lambda d: d.__setitem__("frame", ["a", "b", "c"]), "frame", "cannot be stored as int32"),
    (lambda d: d.__setitem__("extra", [1, 2, 3]), "extra", "not in schema"),
    (lambda d: d.__setitem__("class_name", ["Car", None, "Car"]), "class_name", "null"),
])
def test_writer_names_file_and_column(tmp_path, mutate, column, msg):
    d = _dets()
    mutate(d)
    with pytest.raises(SchemaError) as ei:
        schema.write_parquet(d, "detections", tmp_path / "d.parquet")
    assert f"d.parquet: column '{column}'" in str(ei.value) and msg in str(ei.value)
    assert not (tmp_path / "d.parquet").exists()


def test_reader_names_file_and_column(tmp_path):
    t = schema.to_table(_dets(), schema.load("detections"))
    t = t.set_column(t.schema.get_field_index("x"), "x", t.column("x").cast(pa.float64()))
    pq.write_table(t, tmp_path / "bad.parquet")
    with pytest.raises(SchemaError, match=r"bad.parquet: column 'x': has type double, schema detections/2 says float32"):
        schema.read_parquet(tmp_path / "bad.parquet", "detections")


def test_truncated_parquet_is_named(tmp_path):
    p = schema.write_parquet(_dets(), "detections", tmp_path / "d.parquet")
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(SchemaError, match=r"d.parquet: not a readable Parquet file"):
        schema.read_parquet(p, "detections")
