-- name: success_by_goal_source
-- description: Success rate of episodes whose goal came from memory versus the gallery.
SELECT goal_source,
       COUNT(*) AS episodes,
       ROUND(AVG(CASE WHEN success THEN 1.0 ELSE 0.0 END), 3) AS success_rate,
       ROUND(AVG(length), 1) AS mean_length
FROM episodes
GROUP BY goal_source
ORDER BY goal_source;
