-- name: policy_versions
-- description: Per run and acting policy version (the lifelong explorer takes up each new checkpoint): episodes, success rate, mean length and mean reward per step.
SELECT e.run_id,
       e.policy_version,
       COUNT(*) AS episodes,
       ROUND(AVG(CASE WHEN e.success THEN 1.0 ELSE 0.0 END), 3) AS success_rate,
       ROUND(AVG(e.length), 1) AS mean_length,
       ROUND(AVG(t.mean_reward), 4) AS mean_reward_per_step
FROM episodes e
LEFT JOIN (SELECT episode_id, AVG(reward) AS mean_reward FROM transitions GROUP BY episode_id) t
  ON t.episode_id = e.episode_id
GROUP BY e.run_id, e.policy_version
ORDER BY e.run_id, e.policy_version;
