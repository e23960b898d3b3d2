-- name: run_summary
-- description: Per run: episodes, success rate, mean SPL and length, frames recorded.
SELECT r.run_id,
       r.kind,
       r.seed,
       COUNT(DISTINCT e.episode_id) AS episodes,
       ROUND(AVG(CASE WHEN e.success THEN 1.0 ELSE 0.0 END), 3) AS success_rate,
       ROUND(AVG(e.spl), 3) AS mean_spl,
       ROUND(AVG(e.length), 1) AS mean_length,
       (SELECT COUNT(*) FROM observations o WHERE o.run_id = r.run_id) AS frames
FROM runs r
LEFT JOIN episodes e ON e.run_id = r.run_id
GROUP BY r.run_id, r.kind, r.seed
ORDER BY r.run_id;
