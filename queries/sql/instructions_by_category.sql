-- name: instructions_by_category
-- description: Self-generated and held-out instructions per category.
SELECT category,
       SUM(CASE WHEN held_out THEN 0 ELSE 1 END) AS generated,
       SUM(CASE WHEN held_out THEN 1 ELSE 0 END) AS held_out,
       COUNT(DISTINCT round) AS rounds
FROM instructions
GROUP BY category
ORDER BY category;
