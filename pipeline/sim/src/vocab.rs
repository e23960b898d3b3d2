//! The indoor vocabulary: object categories with their size, shape and where they belong;
//! colours; room kinds with their wall and floor styles.

use serde::{Deserialize, Serialize};

/// How an object's silhouette is drawn (see `render::profile`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// Solid box, optional horizontal bands (fridge, wardrobe, cabinet...).
    Box,
    /// Top slab on four legs (table, desk).
    Table,
    /// Seat and back on legs (chair, stool).
    Chair,
    /// Low base with back and armrests (sofa, armchair).
    Sofa,
    /// Low wide base with a headboard and pillows (bed).
    Bed,
    /// Pot and round foliage (plant).
    Plant,
    /// Thin pole with a shade (lamp).
    Lamp,
    /// Dark panel on a stand (tv, monitor).
    Screen,
    /// Shelves full of books (bookshelf).
    Shelves,
    /// Box with a round window (washing machine).
    Drum,
    /// Bowl on a pedestal (toilet, sink).
    Bowl,
    /// Tub: low box with a rim (bathtub).
    Tub,
    /// Flat on the floor (rug).
    Flat,
}

/// An object category.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Category {
    pub name: &'static str,
    /// Footprint width (along the object's facing axis' normal) and depth, metres.
    pub width: f32,
    pub depth: f32,
    pub height: f32,
    pub shape: Shape,
    /// Room kinds where the generator places it.
    pub rooms: &'static [&'static str],
    /// Default colour names the generator draws from.
    pub colours: &'static [&'static str],
}

const fn cat(
    name: &'static str,
    width: f32,
    depth: f32,
    height: f32,
    shape: Shape,
    rooms: &'static [&'static str],
    colours: &'static [&'static str],
) -> Category {
    Category { name, width, depth, height, shape, rooms, colours }
}

use Shape::*;

/// Every category the simulator knows (at least 30).
pub const CATEGORIES: &[Category] = &[
    cat("sofa", 2.0, 0.9, 0.85, Sofa, &["living room"], &["red", "grey", "blue", "green", "brown"]),
    cat(
        "armchair",
        0.9,
        0.9,
        0.9,
        Sofa,
        &["living room", "bedroom", "office"],
        &["red", "green", "yellow", "grey"],
    ),
    cat("coffee table", 1.1, 0.6, 0.45, Table, &["living room"], &["brown", "white", "black"]),
    cat("tv", 1.2, 0.3, 1.1, Screen, &["living room", "bedroom"], &["black"]),
    cat(
        "bookshelf",
        1.0,
        0.35,
        1.9,
        Shelves,
        &["living room", "office", "bedroom"],
        &["brown", "white", "black"],
    ),
    cat(
        "plant",
        0.5,
        0.5,
        1.2,
        Plant,
        &["living room", "hallway", "office", "bedroom", "kitchen"],
        &["green"],
    ),
    cat(
        "lamp",
        0.4,
        0.4,
        1.6,
        Lamp,
        &["living room", "bedroom", "office"],
        &["yellow", "white", "black"],
    ),
    cat(
        "rug",
        2.0,
        1.4,
        0.02,
        Flat,
        &["living room", "bedroom"],
        &["red", "blue", "orange", "purple"],
    ),
    cat("piano", 1.5, 0.6, 1.25, Box, &["living room"], &["black", "brown"]),
    cat("bed", 1.6, 2.0, 0.6, Bed, &["bedroom"], &["blue", "white", "pink", "green"]),
    cat("nightstand", 0.5, 0.4, 0.55, Box, &["bedroom"], &["brown", "white"]),
    cat("wardrobe", 1.2, 0.6, 2.0, Box, &["bedroom", "hallway"], &["brown", "white"]),
    cat("dresser", 1.0, 0.5, 0.9, Box, &["bedroom"], &["brown", "white"]),
    cat("desk", 1.4, 0.7, 0.75, Table, &["office", "bedroom"], &["brown", "white", "black"]),
    cat("office chair", 0.6, 0.6, 1.0, Chair, &["office"], &["black", "blue", "grey"]),
    cat("monitor", 0.6, 0.2, 0.5, Screen, &["office"], &["black"]),
    cat("printer", 0.5, 0.45, 0.4, Box, &["office"], &["white", "grey"]),
    cat("filing cabinet", 0.5, 0.6, 1.3, Box, &["office"], &["grey", "white"]),
    cat("fridge", 0.8, 0.7, 1.8, Box, &["kitchen"], &["white", "grey", "black"]),
    cat("oven", 0.6, 0.6, 0.9, Box, &["kitchen"], &["black", "white", "grey"]),
    cat("dishwasher", 0.6, 0.6, 0.85, Box, &["kitchen"], &["white", "grey"]),
    cat("kitchen island", 1.6, 0.9, 0.9, Box, &["kitchen"], &["white", "brown", "blue"]),
    cat("dining table", 1.6, 0.9, 0.75, Table, &["kitchen", "dining room"], &["brown", "white"]),
    cat(
        "chair",
        0.45,
        0.45,
        0.9,
        Chair,
        &["kitchen", "dining room", "office"],
        &["brown", "white", "red", "black"],
    ),
    cat(
        "trash can",
        0.4,
        0.4,
        0.6,
        Box,
        &["kitchen", "office", "bathroom"],
        &["grey", "black", "white"],
    ),
    cat("toilet", 0.45, 0.7, 0.8, Bowl, &["bathroom"], &["white"]),
    cat("sink", 0.6, 0.5, 0.9, Bowl, &["bathroom", "kitchen", "laundry room"], &["white", "grey"]),
    cat("bathtub", 0.8, 1.7, 0.55, Tub, &["bathroom"], &["white"]),
    cat(
        "washing machine",
        0.6,
        0.6,
        0.85,
        Drum,
        &["laundry room", "bathroom", "kitchen"],
        &["white"],
    ),
    cat(
        "laundry basket",
        0.5,
        0.4,
        0.55,
        Box,
        &["laundry room", "bathroom", "bedroom"],
        &["white", "blue", "yellow"],
    ),
    cat("shoe rack", 0.9, 0.35, 0.7, Shelves, &["hallway"], &["brown", "black", "white"]),
    cat("coat rack", 0.5, 0.5, 1.8, Lamp, &["hallway"], &["brown", "black"]),
    cat("mirror", 0.6, 0.1, 1.7, Screen, &["hallway", "bathroom", "bedroom"], &["white"]),
    cat("bench", 1.2, 0.4, 0.45, Table, &["hallway", "dining room"], &["brown", "black"]),
    cat(
        "cabinet",
        0.9,
        0.5,
        1.0,
        Box,
        &["dining room", "kitchen", "living room"],
        &["brown", "white"],
    ),
];

/// The category called `name`.
pub fn category(name: &str) -> Option<&'static Category> {
    CATEGORIES.iter().find(|c| c.name == name)
}

/// Named colours and their RGB.
pub const COLOURS: &[(&str, [u8; 3])] = &[
    ("red", [190, 40, 40]),
    ("orange", [230, 130, 40]),
    ("yellow", [225, 200, 60]),
    ("green", [60, 150, 70]),
    ("blue", [50, 80, 190]),
    ("purple", [120, 60, 160]),
    ("pink", [225, 140, 170]),
    ("brown", [125, 82, 45]),
    ("black", [30, 30, 34]),
    ("grey", [128, 128, 132]),
    ("white", [232, 232, 228]),
];

pub fn colour(name: &str) -> Option<[u8; 3]> {
    COLOURS.iter().find(|c| c.0 == name).map(|c| c.1)
}

/// Instance sizes scale the category's dimensions.
pub const SIZES: &[(&str, f32)] = &[("small", 0.8), ("medium", 1.0), ("large", 1.2)];

pub fn size_scale(name: &str) -> Option<f32> {
    SIZES.iter().find(|s| s.0 == name).map(|s| s.1)
}

/// Wall and floor looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WallStyle {
    Paint,
    Stripes,
    Tiles,
    Wallpaper,
    Wood,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FloorStyle {
    Planks,
    Tiles,
    Carpet,
    Concrete,
}

/// A room kind with its default looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoomKind {
    pub name: &'static str,
    pub wall: WallStyle,
    pub wall_rgb: [u8; 3],
    pub floor: FloorStyle,
    pub floor_rgb: [u8; 3],
}

pub const ROOM_KINDS: &[RoomKind] = &[
    RoomKind {
        name: "kitchen",
        wall: WallStyle::Tiles,
        wall_rgb: [225, 215, 175],
        floor: FloorStyle::Tiles,
        floor_rgb: [170, 160, 150],
    },
    RoomKind {
        name: "bathroom",
        wall: WallStyle::Tiles,
        wall_rgb: [160, 200, 220],
        floor: FloorStyle::Tiles,
        floor_rgb: [200, 205, 210],
    },
    RoomKind {
        name: "bedroom",
        wall: WallStyle::Wallpaper,
        wall_rgb: [205, 170, 195],
        floor: FloorStyle::Carpet,
        floor_rgb: [150, 120, 110],
    },
    RoomKind {
        name: "living room",
        wall: WallStyle::Paint,
        wall_rgb: [185, 200, 160],
        floor: FloorStyle::Planks,
        floor_rgb: [140, 100, 65],
    },
    RoomKind {
        name: "office",
        wall: WallStyle::Stripes,
        wall_rgb: [165, 175, 215],
        floor: FloorStyle::Carpet,
        floor_rgb: [95, 100, 115],
    },
    RoomKind {
        name: "hallway",
        wall: WallStyle::Wood,
        wall_rgb: [200, 190, 175],
        floor: FloorStyle::Planks,
        floor_rgb: [120, 90, 60],
    },
    RoomKind {
        name: "dining room",
        wall: WallStyle::Wallpaper,
        wall_rgb: [215, 190, 150],
        floor: FloorStyle::Planks,
        floor_rgb: [150, 110, 70],
    },
    RoomKind {
        name: "laundry room",
        wall: WallStyle::Paint,
        wall_rgb: [200, 215, 210],
        floor: FloorStyle::Concrete,
        floor_rgb: [150, 150, 145],
    },
];

pub fn room_kind(name: &str) -> Option<&'static RoomKind> {
    ROOM_KINDS.iter().find(|k| k.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vocabulary_is_large_and_consistent() {
        assert!(CATEGORIES.len() >= 30, "{} categories", CATEGORIES.len());
        let mut names: Vec<_> = CATEGORIES.iter().map(|c| c.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), CATEGORIES.len(), "duplicate category");
        for c in CATEGORIES {
            assert!(c.rooms.iter().all(|r| room_kind(r).is_some()), "{}", c.name);
            assert!(c.colours.iter().all(|k| colour(k).is_some()), "{}", c.name);
        }
    }
}
