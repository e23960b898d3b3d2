//! The MCAP reader (records, chunks, decompression, CRCs, metadata) on arbitrary bytes, as a
//! whole file and as a growing one (`ingest --follow`) fed in pieces; the seed corpus is the
//! sample recording.
#![no_main]

use alldaynav_ingest::read::{GrowingFile, Recording, read_bytes};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut rec = Recording::default();
    let _ = read_bytes(data, "fuzz.mcap", true, &mut rec);
    // The first byte picks the piece size, so records are cut at every kind of place.
    let Some((&k, rest)) = data.split_first() else { return };
    let mut g = GrowingFile::new(std::path::Path::new("fuzz.mcap"));
    let mut rec = Recording::default();
    for piece in rest.chunks(usize::from(k) * 97 + 1) {
        if g.push(piece, &mut rec).is_err() {
            return;
        }
        rec.messages.clear();
    }
    let _ = g.finish(&mut rec);
});
