-- name: self_instruction_rounds
-- description: Each self-instruction round of each run: the memory version it read, how many instructions per category.
SELECT run_id, round, memory_version,
       COUNT(*) AS instructions,
       SUM(CASE WHEN category = 'object' THEN 1 ELSE 0 END) AS object,
       SUM(CASE WHEN category = 'functional' THEN 1 ELSE 0 END) AS functional,
       SUM(CASE WHEN category = 'spatial' THEN 1 ELSE 0 END) AS spatial,
       SUM(CASE WHEN category = 'compositional' THEN 1 ELSE 0 END) AS compositional,
       SUM(CASE WHEN category = 'temporal' THEN 1 ELSE 0 END) AS temporal
FROM instructions
WHERE NOT held_out
GROUP BY run_id, round, memory_version
ORDER BY run_id, round;
