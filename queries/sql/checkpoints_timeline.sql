-- name: checkpoints_timeline
-- description: Policy and critic checkpoints in order, with the lake snapshot each was trained from.
SELECT run_id, kind, version, train_step, array_to_string(trained_from, ',') AS trained_from, path
FROM checkpoints
ORDER BY run_id, kind, version;
