//! The Foxglove decoders (protobuf and JSON) on arbitrary bytes.
#![no_main]

use alldaynav_ingest::foxglove;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for encoding in ["protobuf", "json"] {
        let _ = foxglove::decode_image("foxglove.CompressedImage", encoding, data);
        let _ = foxglove::decode_image("foxglove.RawImage", encoding, data);
        let _ = foxglove::decode_pose(encoding, data);
    }
});
