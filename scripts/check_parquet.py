#!/usr/bin/env python3
"""Reads a `lake export` folder with pyarrow and DuckDB, as a user would.

Prints one JSON object: per table the row counts pyarrow and DuckDB see, plus the result of
a join query in DuckDB. Exit code 2 when pyarrow or duckdb is not installed.
"""
import json
import sys
from pathlib import Path

try:
    import duckdb
    import pyarrow.parquet as pq
except ImportError as e:  # the test decides whether that is a failure
    print(f"missing python module: {e.name} (pip install duckdb pyarrow)", file=sys.stderr)
    sys.exit(2)


def main(root: Path) -> None:
    out = {"tables": {}}
    con = duckdb.connect()
    for table_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        t = pq.read_table(table_dir)
        n_duck = con.execute(
            f"SELECT COUNT(*) FROM read_parquet('{table_dir}/*.parquet')"
        ).fetchone()[0]
        out["tables"][table_dir.name] = {
            "pyarrow_rows": t.num_rows,
            "duckdb_rows": n_duck,
            "columns": t.schema.names,
        }
    # A join across tables, the kind of question people ask of experience history.
    rows = con.execute(
        f"""
        SELECT e.goal_source, COUNT(*) AS episodes, SUM(t.n) AS steps
        FROM read_parquet('{root}/episodes/*.parquet') e
        JOIN (SELECT episode_id, COUNT(*) AS n FROM read_parquet('{root}/transitions/*.parquet')
              GROUP BY episode_id) t USING (episode_id)
        GROUP BY e.goal_source ORDER BY e.goal_source
        """
    ).fetchall()
    out["duckdb_join"] = [list(r) for r in rows]
    emb = con.execute(
        f"SELECT len(embedding) FROM read_parquet('{root}/memory/*.parquet') LIMIT 1"
    ).fetchone()
    out["memory_embedding_len"] = emb[0] if emb else None
    print(json.dumps(out))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
