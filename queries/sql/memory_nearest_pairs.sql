-- name: memory_nearest_pairs
-- description: The ten most similar pairs of memory entries by image embedding (dedup audit).
SELECT a.entry_id AS entry_a, b.entry_id AS entry_b,
       ROUND(cosine_similarity(a.embedding, b.embedding), 4) AS similarity
FROM memory a JOIN memory b ON a.entry_id < b.entry_id
ORDER BY similarity DESC, entry_a, entry_b
LIMIT 10;
