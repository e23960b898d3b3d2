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
        // Any declared size: the encoder checks it against the bytes present before it
        // allocates (a 911-byte message declaring width 0x55555556 once overflowed it).
        let _ = frames::encode_raw(img.width, img.height, &img.encoding, img.step, &img.data);
    }
    let _ = frames::probe(data);
});
