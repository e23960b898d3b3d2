-- name: tables
-- description: Every lake table with its row count.
SELECT 'runs' AS table_name, COUNT(*) AS row_count FROM runs
UNION ALL SELECT 'observations', COUNT(*) FROM observations
UNION ALL SELECT 'transitions', COUNT(*) FROM transitions
UNION ALL SELECT 'keyframes', COUNT(*) FROM keyframes
UNION ALL SELECT 'memory', COUNT(*) FROM memory
UNION ALL SELECT 'memory_events', COUNT(*) FROM memory_events
UNION ALL SELECT 'instructions', COUNT(*) FROM instructions
UNION ALL SELECT 'episodes', COUNT(*) FROM episodes
UNION ALL SELECT 'checkpoints', COUNT(*) FROM checkpoints
UNION ALL SELECT 'evaluations', COUNT(*) FROM evaluations
UNION ALL SELECT 'gallery', COUNT(*) FROM gallery
UNION ALL SELECT 'features', COUNT(*) FROM features
UNION ALL SELECT 'hindsight', COUNT(*) FROM hindsight
UNION ALL SELECT 'lineage', COUNT(*) FROM lineage
ORDER BY table_name;
