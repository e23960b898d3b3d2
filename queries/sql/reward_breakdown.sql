-- name: reward_breakdown
-- description: Reward components summed per run: success, progress, step and collision parts.
SELECT run_id,
       COUNT(*) AS transitions,
       ROUND(SUM(reward_success), 2) AS success,
       ROUND(SUM(reward_progress), 2) AS progress,
       ROUND(SUM(reward_step), 2) AS step,
       ROUND(SUM(reward_collision), 2) AS collision,
       ROUND(SUM(reward), 2) AS total,
       SUM(CASE WHEN collision THEN 1 ELSE 0 END) AS collisions
FROM transitions
GROUP BY run_id
ORDER BY run_id;
