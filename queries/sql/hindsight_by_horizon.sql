-- name: hindsight_by_horizon
-- description: Hindsight samples (`alldaynav relabel`) per run, rule and horizon band: how many, the share inside their goal's success region (the stop targets), the mean distance to the goal view and the mean relabelled reward.
SELECT run_id,
       rule,
       MIN(horizon) AS from_horizon,
       MAX(horizon) AS to_horizon,
       COUNT(*) AS samples,
       ROUND(AVG(CASE WHEN reached THEN 1.0 ELSE 0.0 END), 3) AS reached_share,
       ROUND(AVG(distance_m), 2) AS mean_distance_m,
       ROUND(AVG(reward), 3) AS mean_reward
FROM hindsight
GROUP BY run_id, rule,
         CASE WHEN horizon = 0 THEN 0 WHEN horizon <= 8 THEN 1 WHEN horizon <= 24 THEN 2 ELSE 3 END
ORDER BY run_id, rule, from_horizon;
