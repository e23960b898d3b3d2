-- name: memory_growth_per_episode
-- description: Memory size after each episode (the paper's memory growth table), with the episode's inserts and replacements.
WITH per_episode AS (
    SELECT o.run_id, o.episode_id,
           SUM(CASE WHEN e.kind = 'insert' THEN 1 ELSE 0 END) AS inserted,
           SUM(CASE WHEN e.kind = 'replace' THEN 1 ELSE 0 END) AS replaced
    FROM memory_events e
    JOIN observations o ON e.obs_id = o.obs_id
    GROUP BY o.run_id, o.episode_id
)
SELECT run_id, episode_id, inserted, replaced,
       SUM(inserted) OVER (PARTITION BY run_id ORDER BY episode_id
                           ROWS BETWEEN UNBOUNDED PRECEDING AND CURRENT ROW) AS memory_size
FROM per_episode
ORDER BY run_id, episode_id;
