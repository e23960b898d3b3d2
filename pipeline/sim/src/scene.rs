//! Scene files: the documented, versioned JSON format of `data_samples/scenes/`, and its
//! validation into a [`Scene`].
//!
//! Format (version 1), all lengths in metres, angles in degrees, x to the east, y to the north:
//!
//! ```json
//! {
//!   "format": "alldaynav-scene", "version": 1, "name": "S1",
//!   "rooms":   [{"name": "kitchen", "kind": "kitchen", "rect": [0, 0, 4, 3.5]}],
//!   "doors":   [{"rooms": ["kitchen", "hallway"], "at": [4, 1.5], "width": 0.9}],
//!   "windows": [{"room": "kitchen", "side": "south", "from": 0.8, "to": 2.4}],
//!   "objects": [{"id": "fridge-1", "category": "fridge", "colour": "white",
//!                "size": "medium", "at": [0.5, 3.0], "facing": "east"}],
//!   "starts":  [[2.0, 1.5, 90.0]],
//!   "events":  [{"after_episode": 20, "kind": "move", "object": "sofa-1", "to": [5, 2]}]
//! }
//! ```
//!
//! Rooms are axis-aligned rectangles that tile the plan without overlap; every room edge is a
//! wall (0.1 m thick) except where a door opens onto a neighbouring room. A window sits on an
//! outer wall of its room (`from`/`to` along that wall). An object stands at `at` (its
//! footprint centre), its front towards `facing`. `starts` are fixed start poses (x, y,
//! heading). `events` change the scene after a given episode (dynamic scenes).

use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::vocab::{self, Category, RoomKind};

/// Current version of the scene format.
pub const SCENE_FORMAT_VERSION: u32 = 1;
/// Wall thickness, metres.
pub const WALL_THICKNESS: f32 = 0.1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    pub format: String,
    pub version: u32,
    pub name: String,
    pub rooms: Vec<RoomSpec>,
    #[serde(default)]
    pub doors: Vec<DoorSpec>,
    #[serde(default)]
    pub windows: Vec<WindowSpec>,
    pub objects: Vec<ObjectSpec>,
    #[serde(default)]
    pub starts: Vec<[f32; 3]>,
    #[serde(default)]
    pub events: Vec<EventSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomSpec {
    pub name: String,
    pub kind: String,
    /// [x0, y0, x1, y1]
    pub rect: [f32; 4],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoorSpec {
    pub rooms: [String; 2],
    /// A point on the shared wall: the door's centre.
    pub at: [f32; 2],
    pub width: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    North,
    South,
    East,
    West,
}

impl Side {
    /// Heading in radians of the outward normal (east = 0, north = pi/2).
    pub fn yaw(self) -> f32 {
        match self {
            Side::East => 0.0,
            Side::North => std::f32::consts::FRAC_PI_2,
            Side::West => std::f32::consts::PI,
            Side::South => -std::f32::consts::FRAC_PI_2,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowSpec {
    pub room: String,
    pub side: Side,
    /// Start and end along the wall (x for north/south walls, y for east/west).
    pub from: f32,
    pub to: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    pub id: String,
    pub category: String,
    pub colour: String,
    #[serde(default = "medium")]
    pub size: String,
    pub at: [f32; 2],
    pub facing: Side,
}

fn medium() -> String {
    "medium".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum EventKind {
    Move {
        object: String,
        to: [f32; 2],
        #[serde(default)]
        facing: Option<Side>,
    },
    Add {
        object: ObjectSpec,
    },
    Remove {
        object: String,
    },
}

// No deny_unknown_fields here: serde cannot combine it with `flatten`; the flattened
// `EventKind` rejects unknown fields itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventSpec {
    /// Applies from this episode index on (0-based).
    pub after_episode: u32,
    #[serde(flatten)]
    pub change: EventKind,
}

/// A validated room.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    pub name: String,
    pub kind: &'static RoomKind,
    pub rect: [f32; 4],
}

impl Room {
    pub fn contains(&self, x: f32, y: f32) -> bool {
        x >= self.rect[0] && x < self.rect[2] && y >= self.rect[1] && y < self.rect[3]
    }
    pub fn area(&self) -> f32 {
        (self.rect[2] - self.rect[0]) * (self.rect[3] - self.rect[1])
    }
}

/// A validated object instance.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub id: String,
    pub category: &'static Category,
    pub colour_name: String,
    pub rgb: [u8; 3],
    pub size_name: String,
    pub x: f32,
    pub y: f32,
    pub facing: Side,
    /// Axis-aligned footprint half extents (x, y) after rotation.
    pub half: [f32; 2],
    pub height: f32,
    /// Index of the room the object stands in.
    pub room: usize,
}

impl Object {
    /// "a large red sofa", for captions.
    pub fn describe(&self) -> String {
        if self.size_name == "medium" {
            format!("{} {}", self.colour_name, self.category.name)
        } else {
            format!("{} {} {}", self.size_name, self.colour_name, self.category.name)
        }
    }
}

/// A validated window.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub room: usize,
    pub side: Side,
    pub from: f32,
    pub to: f32,
}

/// A validated door: an opening in the wall between two rooms.
#[derive(Debug, Clone, PartialEq)]
pub struct Door {
    pub rooms: [usize; 2],
    pub at: [f32; 2],
    pub width: f32,
    /// Whether the shared wall is vertical (constant x).
    pub vertical: bool,
}

/// A validated scene at one point of its event schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub name: String,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
    pub windows: Vec<Window>,
    pub objects: Vec<Object>,
    pub starts: Vec<[f32; 3]>,
    /// Bounding box of all rooms [x0, y0, x1, y1].
    pub bounds: [f32; 4],
    /// The file it came from, for applying events later.
    pub file: SceneFile,
    /// Number of events applied.
    pub events_applied: usize,
}

fn bad(item: impl Into<String>, reason: impl Into<String>) -> SimError {
    SimError::InvalidScene { item: item.into(), reason: reason.into() }
}

const EPS: f32 = 1e-4;

impl SceneFile {
    /// Parses JSON; syntax errors name the line and column.
    pub fn parse(text: &str) -> Result<Self, SimError> {
        serde_json::from_str(text).map_err(|e| SimError::SceneSyntax {
            line: e.line(),
            column: e.column(),
            reason: e.to_string(),
        })
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Validates the scene as it is before any event.
    pub fn validate(&self) -> Result<Scene, SimError> {
        self.validate_at_episode(0)
    }

    /// Validates the scene with every event scheduled up to `episode` applied, in file order.
    pub fn validate_at_episode(&self, episode: u32) -> Result<Scene, SimError> {
        if self.format != "alldaynav-scene" {
            return Err(bad(
                "format",
                format!("expected \"alldaynav-scene\", found {:?}", self.format),
            ));
        }
        if self.version != SCENE_FORMAT_VERSION {
            return Err(bad(
                "version",
                format!(
                    "unsupported version {} (this build reads {SCENE_FORMAT_VERSION})",
                    self.version
                ),
            ));
        }
        let mut objects = self.objects.clone();
        let mut applied = 0;
        for (i, ev) in self.events.iter().enumerate() {
            if ev.after_episode > episode {
                continue;
            }
            applied += 1;
            let item = format!("events[{i}]");
            match &ev.change {
                EventKind::Move { object, to, facing } => {
                    let o = objects
                        .iter_mut()
                        .find(|o| &o.id == object)
                        .ok_or_else(|| bad(&item, format!("moves unknown object `{object}`")))?;
                    o.at = *to;
                    if let Some(f) = facing {
                        o.facing = *f;
                    }
                }
                EventKind::Add { object } => {
                    if objects.iter().any(|o| o.id == object.id) {
                        return Err(bad(
                            &item,
                            format!("adds `{}` which already exists", object.id),
                        ));
                    }
                    objects.push(object.clone());
                }
                EventKind::Remove { object } => {
                    let n = objects.len();
                    objects.retain(|o| &o.id != object);
                    if objects.len() == n {
                        return Err(bad(&item, format!("removes unknown object `{object}`")));
                    }
                }
            }
        }
        let mut scene = self.validate_layout(&objects)?;
        scene.events_applied = applied;
        Ok(scene)
    }

    fn validate_layout(&self, objects: &[ObjectSpec]) -> Result<Scene, SimError> {
        if self.rooms.is_empty() {
            return Err(bad("rooms", "a scene needs at least one room"));
        }
        let mut rooms = Vec::new();
        for (i, r) in self.rooms.iter().enumerate() {
            let item = format!("rooms[{i}] `{}`", r.name);
            let kind = vocab::room_kind(&r.kind).ok_or_else(|| {
                bad(
                    &item,
                    format!(
                        "unknown room kind `{}` (known: {})",
                        r.kind,
                        vocab::ROOM_KINDS.iter().map(|k| k.name).collect::<Vec<_>>().join(", ")
                    ),
                )
            })?;
            let [x0, y0, x1, y1] = r.rect;
            if !(x1 - x0 >= 1.0 && y1 - y0 >= 1.0) || r.rect.iter().any(|v| !v.is_finite()) {
                return Err(bad(&item, "rect must be [x0, y0, x1, y1] with sides of at least 1 m"));
            }
            if rooms.iter().any(|o: &Room| o.name == r.name) {
                return Err(bad(&item, "duplicate room name"));
            }
            rooms.push(Room { name: r.name.clone(), kind, rect: r.rect });
        }
        for i in 0..rooms.len() {
            for j in i + 1..rooms.len() {
                let (a, b) = (rooms[i].rect, rooms[j].rect);
                let ox = a[2].min(b[2]) - a[0].max(b[0]);
                let oy = a[3].min(b[3]) - a[1].max(b[1]);
                if ox > EPS && oy > EPS {
                    return Err(bad(
                        format!("rooms[{j}] `{}`", rooms[j].name),
                        format!("overlaps room `{}` by {ox:.2} x {oy:.2} m", rooms[i].name),
                    ));
                }
            }
        }
        let bounds = rooms.iter().fold([f32::MAX, f32::MAX, f32::MIN, f32::MIN], |b, r| {
            [b[0].min(r.rect[0]), b[1].min(r.rect[1]), b[2].max(r.rect[2]), b[3].max(r.rect[3])]
        });
        let room_of = |name: &str| rooms.iter().position(|r| r.name == name);

        let mut doors = Vec::new();
        for (i, d) in self.doors.iter().enumerate() {
            let item = format!("doors[{i}]");
            let a = room_of(&d.rooms[0])
                .ok_or_else(|| bad(&item, format!("unknown room `{}`", d.rooms[0])))?;
            let b = room_of(&d.rooms[1])
                .ok_or_else(|| bad(&item, format!("unknown room `{}`", d.rooms[1])))?;
            if a == b {
                return Err(bad(&item, "a door joins two different rooms"));
            }
            if !(0.6..=3.0).contains(&d.width) {
                return Err(bad(&item, format!("width {} m is outside 0.6..3.0", d.width)));
            }
            let (ra, rb) = (rooms[a].rect, rooms[b].rect);
            let [x, y] = d.at;
            let half = d.width / 2.0;
            // Shared vertical wall (constant x) or horizontal wall (constant y).
            let vertical = ((ra[2] - rb[0]).abs() < EPS || (rb[2] - ra[0]).abs() < EPS)
                && (x - ra[2]).abs().min((x - ra[0]).abs()) < EPS;
            let horizontal = ((ra[3] - rb[1]).abs() < EPS || (rb[3] - ra[1]).abs() < EPS)
                && (y - ra[3]).abs().min((y - ra[1]).abs()) < EPS;
            let ok = if vertical {
                let lo = ra[1].max(rb[1]);
                let hi = ra[3].min(rb[3]);
                y - half >= lo + WALL_THICKNESS - EPS && y + half <= hi - WALL_THICKNESS + EPS
            } else if horizontal {
                let lo = ra[0].max(rb[0]);
                let hi = ra[2].min(rb[2]);
                x - half >= lo + WALL_THICKNESS - EPS && x + half <= hi - WALL_THICKNESS + EPS
            } else {
                false
            };
            if !ok {
                return Err(bad(
                    &item,
                    format!(
                        "({x}, {y}) with width {} is not within the wall shared by `{}` and `{}`",
                        d.width, d.rooms[0], d.rooms[1]
                    ),
                ));
            }
            doors.push(Door { rooms: [a, b], at: d.at, width: d.width, vertical });
        }

        let mut windows = Vec::new();
        for (i, w) in self.windows.iter().enumerate() {
            let item = format!("windows[{i}]");
            let r =
                room_of(&w.room).ok_or_else(|| bad(&item, format!("unknown room `{}`", w.room)))?;
            let rect = rooms[r].rect;
            let (lo, hi, on_outer) = match w.side {
                Side::North => (rect[0], rect[2], (rect[3] - bounds[3]).abs() < EPS),
                Side::South => (rect[0], rect[2], (rect[1] - bounds[1]).abs() < EPS),
                Side::East => (rect[1], rect[3], (rect[2] - bounds[2]).abs() < EPS),
                Side::West => (rect[1], rect[3], (rect[0] - bounds[0]).abs() < EPS),
            };
            if !on_outer {
                return Err(bad(
                    &item,
                    format!("the {:?} wall of `{}` is not an outer wall", w.side, w.room),
                ));
            }
            if !(w.from >= lo + WALL_THICKNESS - EPS
                && w.to <= hi - WALL_THICKNESS + EPS
                && w.to - w.from >= 0.3)
            {
                return Err(bad(
                    &item,
                    format!("span {}..{} does not fit the wall ({lo}..{hi})", w.from, w.to),
                ));
            }
            windows.push(Window { room: r, side: w.side, from: w.from, to: w.to });
        }

        let mut objs: Vec<Object> = Vec::new();
        for (i, o) in objects.iter().enumerate() {
            let item = format!("objects[{i}] `{}`", o.id);
            let category = vocab::category(&o.category).ok_or_else(|| {
                bad(
                    &item,
                    format!(
                        "unknown category `{}` ({} known, e.g. sofa, bed, sink)",
                        o.category,
                        vocab::CATEGORIES.len()
                    ),
                )
            })?;
            let rgb = vocab::colour(&o.colour).ok_or_else(|| {
                bad(
                    &item,
                    format!(
                        "unknown colour `{}` (known: {})",
                        o.colour,
                        vocab::COLOURS.iter().map(|c| c.0).collect::<Vec<_>>().join(", ")
                    ),
                )
            })?;
            let scale = vocab::size_scale(&o.size).ok_or_else(|| {
                bad(&item, format!("unknown size `{}` (small, medium, large)", o.size))
            })?;
            if objs.iter().any(|p| p.id == o.id) {
                return Err(bad(&item, "duplicate object id"));
            }
            let (w, d) = (category.width * scale, category.depth * scale);
            // Width runs along the wall the object backs onto; facing east/west swaps axes.
            let half = match o.facing {
                Side::North | Side::South => [w / 2.0, d / 2.0],
                Side::East | Side::West => [d / 2.0, w / 2.0],
            };
            let [x, y] = o.at;
            let room = rooms
                .iter()
                .position(|r| r.contains(x, y))
                .ok_or_else(|| bad(&item, format!("({x}, {y}) is outside every room")))?;
            let rect = rooms[room].rect;
            let inner = WALL_THICKNESS / 2.0;
            if x - half[0] < rect[0] + inner - EPS
                || x + half[0] > rect[2] - inner + EPS
                || y - half[1] < rect[1] + inner - EPS
                || y + half[1] > rect[3] - inner + EPS
            {
                return Err(bad(
                    &item,
                    format!("its footprint crosses a wall of room `{}`", rooms[room].name),
                ));
            }
            if category.shape != vocab::Shape::Flat {
                for p in objs.iter().filter(|p| p.category.shape != vocab::Shape::Flat) {
                    let ox =
                        (x + half[0]).min(p.x + p.half[0]) - (x - half[0]).max(p.x - p.half[0]);
                    let oy =
                        (y + half[1]).min(p.y + p.half[1]) - (y - half[1]).max(p.y - p.half[1]);
                    if ox > 0.02 && oy > 0.02 {
                        return Err(bad(&item, format!("overlaps object `{}`", p.id)));
                    }
                }
            }
            for (di, door) in doors.iter().enumerate() {
                let (dx, dy) =
                    if door.vertical { (0.6, door.width / 2.0) } else { (door.width / 2.0, 0.6) };
                if (x - door.at[0]).abs() < half[0] + dx
                    && (y - door.at[1]).abs() < half[1] + dy
                    && category.shape != vocab::Shape::Flat
                {
                    return Err(bad(&item, format!("blocks doors[{di}]")));
                }
            }
            objs.push(Object {
                id: o.id.clone(),
                category,
                colour_name: o.colour.clone(),
                rgb,
                size_name: o.size.clone(),
                x,
                y,
                facing: o.facing,
                half,
                height: category.height * scale,
                room,
            });
        }
        for (i, s) in self.starts.iter().enumerate() {
            if !rooms.iter().any(|r| r.contains(s[0], s[1])) {
                return Err(bad(format!("starts[{i}]"), "outside every room"));
            }
        }
        Ok(Scene {
            name: self.name.clone(),
            rooms,
            doors,
            windows,
            objects: objs,
            starts: self.starts.clone(),
            bounds,
            file: self.clone(),
            events_applied: 0,
        })
    }
}

impl Scene {
    /// Index of the room containing (x, y).
    pub fn room_at(&self, x: f32, y: f32) -> Option<usize> {
        self.rooms.iter().position(|r| r.contains(x, y))
    }

    pub fn area(&self) -> f32 {
        self.rooms.iter().map(Room::area).sum()
    }
}
