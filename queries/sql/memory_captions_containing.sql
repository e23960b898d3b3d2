-- name: memory_captions_containing
-- description: Memory entries whose caption contains a word (--param word=sofa), case-insensitive.
-- param: word = room
SELECT entry_id, timestamp, revision, caption
FROM memory
WHERE strpos(lower(caption), lower(${word})) > 0
ORDER BY timestamp, entry_id;
