//! Every ROS 2 CDR decoder, and the raw-image encoder, on arbitrary bytes: errors, never
//! panics or huge allocations.
#![no_main]

use alldaynav_ingest::{frames, ros};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ros::CompressedImage::decode(data);
    let _ = ros::Odometry::decode(data);
    let _ = ros::PoseStamped::decode(data);
    let _ = ros::Twist::decode(data);
    let _ = ros::LaserScan::decode(data);
    if let Ok(img) = ros::Image::decode(data) {
        // Keep the image small so the fuzzer spends its time on parsing, not on pixels.
        if u64::from(img.width) * u64::from(img.height) <= 1 << 16 {
            let _ = frames::encode_raw(img.width, img.height, &img.encoding, img.step, &img.data);
        }
    }
    let _ = frames::probe(data);
});
