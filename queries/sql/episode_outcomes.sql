-- name: episode_outcomes
-- description: Episode outcomes by run, in order, with the goal source and confidence.
SELECT run_id, "index", instruction, goal_source, ROUND(confidence, 3) AS confidence,
       fallback_reason, outcome, success, ROUND(spl, 3) AS spl, length
FROM episodes
ORDER BY run_id, "index";
