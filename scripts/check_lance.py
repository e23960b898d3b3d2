#!/usr/bin/env python3
"""Opens a lake written by AllDayNav-rs with lancedb and pylance, as a Python user would.

Usage: check_lance.py LAKE TABLE[,TABLE...]

Lists the tables and reads every named one with lancedb, runs a cosine vector search on
`memory.embedding` with the first entry's own embedding, and a filtered, projected scan of
`observations` with pylance. Prints one JSON object. Exit code 2 when lancedb or pylance is
not installed.
"""
import json
import sys

try:
    import lance
    import lancedb
except ImportError as e:  # the test decides whether that is a failure
    print(f"missing python module: {e.name} (pip install lancedb pylance)", file=sys.stderr)
    sys.exit(2)


def main(root: str, expected: list[str]) -> None:
    db = lancedb.connect(root)
    listed = db.list_tables() if hasattr(db, "list_tables") else db.table_names()
    names = sorted(getattr(listed, "tables", listed))
    missing = sorted(set(expected) - set(names))
    assert not missing, f"lancedb does not list {missing} (it lists {names})"
    rows = {n: db.open_table(n).count_rows() for n in expected}
    for n in expected:
        db.open_table(n).to_arrow()  # every column decodes

    memory = db.open_table("memory").to_arrow()
    first = memory.column("embedding")[0].as_py()
    hits = (
        db.open_table("memory")
        .search(first, vector_column_name="embedding")
        .distance_type("cosine")
        .limit(3)
        .to_arrow()
    )
    nearest = hits.column("entry_id")[0].as_py()

    ds = lance.dataset(f"{root}/observations.lance")
    scan = ds.to_table(columns=["obs_id", "step"], filter="step < 3")
    steps = scan.column("step").to_pylist()
    print(
        json.dumps(
            {
                "tables": names,
                "rows": rows,
                "search_hits": hits.num_rows,
                "nearest_is_itself": nearest == memory.column("entry_id")[0].as_py(),
                "filtered_rows": scan.num_rows,
                "filtered_max_step": max(steps) if steps else None,
                "observations_format": ds.data_storage_version,
                "lance_version": lance.__version__,
                "lancedb_version": lancedb.__version__,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2].split(","))
