//! The MCAP reader (records, chunks, decompression, CRCs, metadata) on arbitrary bytes; the
//! seed corpus is the sample recording.
#![no_main]

use alldaynav_ingest::read::{Recording, read_bytes};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut rec = Recording::default();
    let _ = read_bytes(data, "fuzz.mcap", true, &mut rec);
});
