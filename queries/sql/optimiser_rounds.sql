-- name: optimiser_rounds
-- description: Policy checkpoints with the lifelong optimiser's round (the explorer episode its data reached, the updates owed by then; empty for offline training) and the table versions read.
SELECT run_id,
       version,
       train_step,
       regexp_match(metrics_json, '"round":\{"last_episode":"([^"]*)"')[1] AS last_episode,
       CAST(regexp_match(metrics_json, '"round":\{[^}]*"updates":([0-9]+)')[1] AS BIGINT) AS updates_owed,
       array_to_string(trained_from, ',') AS trained_from
FROM checkpoints
WHERE kind = 'policy'
ORDER BY run_id, version;
