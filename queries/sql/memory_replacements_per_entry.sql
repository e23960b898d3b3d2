-- name: memory_replacements_per_entry
-- description: How often each memory entry's image was replaced, and how often a candidate matched it.
SELECT entry_id,
       SUM(CASE WHEN kind = 'replace' THEN 1 ELSE 0 END) AS replacements,
       SUM(CASE WHEN kind IN ('skip_duplicate', 'skip_worse') THEN 1 ELSE 0 END) AS skipped_matches,
       MAX(t) AS last_decision
FROM memory_events
WHERE entry_id IS NOT NULL
GROUP BY entry_id
ORDER BY replacements DESC, entry_id;
