-- name: goal_fallbacks
-- description: Where each run's goals came from and why the gallery was used, with the mean selection confidence.
SELECT run_id, goal_source, COALESCE(fallback_reason, '') AS fallback_reason,
       COUNT(*) AS episodes,
       ROUND(AVG(confidence), 3) AS mean_confidence
FROM episodes
GROUP BY run_id, goal_source, COALESCE(fallback_reason, '')
ORDER BY run_id, goal_source, fallback_reason;
