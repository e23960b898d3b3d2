-- name: lineage_of_memory
-- description: Which job wrote each memory entry and which table versions that job read.
SELECT m.entry_id, l.job, l.writer, l.table_version, array_to_string(l.reads, ',') AS reads
FROM memory m JOIN lineage l ON m._write_id = l.write_id
ORDER BY m.entry_id;
