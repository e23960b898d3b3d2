-- name: memory_seen_between
-- description: Memory entries whose image was seen in a time window (--param from=... --param to=..., RFC 3339).
-- param: from = 1970-01-01T00:00:00Z
-- param: to = 2100-01-01T00:00:00Z
SELECT entry_id, timestamp, pose_x, pose_y, caption
FROM memory
WHERE timestamp >= CAST(${from} AS TIMESTAMP) AND timestamp <= CAST(${to} AS TIMESTAMP)
ORDER BY timestamp, entry_id;
