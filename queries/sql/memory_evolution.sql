-- name: memory_evolution
-- description: Memory decisions per run and kind (insert, replace, skip_duplicate, skip_worse) with mean similarity.
SELECT run_id, kind, COUNT(*) AS events, ROUND(AVG(similarity), 3) AS mean_similarity
FROM memory_events
GROUP BY run_id, kind
ORDER BY run_id, kind;
