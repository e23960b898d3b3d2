//! Held-out evaluation instructions and their ground truth.
//!
//! 100 instructions per evaluation scene (20 per category), written from the scene file with
//! templates, phrasings and vocabulary of their own, disjoint from the self-instruction
//! generator's (the paper's zero instruction prior; `tests::held_out_vocabulary_is_disjoint`
//! checks it word by word). Each carries the goal region(s) that count as correct:
//! - `objects`: a view that shows any of these object instances (pixel share >= 1%, the share at which a caption names an object);
//! - `rooms`: a pose inside any of these rooms;
//! - `anchor`: a pose in the room the agent was in at that moment of the run.
//!
//! Object regions name instances, so in the dynamic scene they follow the objects when they
//! move; scoring renders against the scene as it is at the episode scored.

use std::collections::BTreeSet;
use std::path::Path;

use alldaynav_sim::render::RenderMeta;
use alldaynav_sim::scene::{Scene, SceneFile};
use alldaynav_sim::{SimConfig, Simulator};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::JobError;
use crate::files::{io_error, read_jsonl, write_jsonl};

/// Minimum share of the frame a target object must cover for a view to count as showing it.
pub const MIN_TARGET_SHARE: f32 = 0.01;
/// Instructions per category and scene.
pub const PER_CATEGORY: usize = 20;
/// Objects of a pair ("the lamp beside the sofa") are at most this far apart, metres.
const PAIR_DISTANCE_M: f32 = 2.5;

/// When a temporal instruction refers to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "at", rename_all = "snake_case")]
pub enum TimeAnchor {
    /// The run's first frame.
    Start,
    /// The run's last frame before the question.
    Latest,
    /// This many minutes before the question.
    MinutesAgo { minutes: f32 },
}

/// The goal region(s) of an instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum GoalTarget {
    Objects { ids: Vec<String> },
    Rooms { names: Vec<String> },
    Anchor { anchor: TimeAnchor },
}

/// One held-out instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeldOutInstruction {
    pub instruction_id: String,
    pub scene: String,
    /// object | functional | spatial | compositional | temporal
    pub category: String,
    pub text: String,
    pub target: GoalTarget,
}

// ---- templates: none of their words (other than object, colour, room names and a few
// function words) occur in the self-instruction generator's output ----

const OBJECT_TEMPLATES: &[&str] = &[
    "Head over to the {o}.",
    "Could you find the {o} for me?",
    "Navigate toward the {o}, please.",
    "Where is the {o}? Bring me near it.",
    "Show me the way to the {o}.",
    "Drive over to the {o}.",
    "Approach the {o}.",
    "I am looking for the {o}.",
];

/// Paraphrased needs and the categories that serve them.
const FUNCTIONAL: &[(&[&str], &[&str])] = &[
    (
        &[
            "My fingers are sticky. Where could I rinse them off?",
            "I would like to scrub my palms with soap.",
            "Where can I clean these greasy fingers?",
        ],
        &["sink"],
    ),
    (
        &[
            "I am exhausted and would like to sleep.",
            "Where could I doze off for an hour?",
            "I am so drowsy I could snooze right now.",
        ],
        &["bed", "sofa"],
    ),
    (
        &[
            "I require a hard copy of this report.",
            "Where can I make a printout?",
            "My boss wants a physical version of this letter.",
        ],
        &["printer"],
    ),
    (
        &[
            "I am thirsty; is there chilled juice anywhere?",
            "Where is the milk kept?",
            "Where are the leftovers from yesterday?",
        ],
        &["fridge"],
    ),
    (
        &[
            "Is there anywhere I could catch a movie?",
            "I would like to see tonight's episode of my series.",
            "Where could the kids enjoy cartoons?",
        ],
        &["tv"],
    ),
    (
        &[
            "These dirty socks and towels must be cleaned.",
            "Where is the detergent kept?",
            "Where should this pile of dirty garments be left?",
        ],
        &["washing machine", "laundry basket"],
    ),
    (
        &[
            "I would like to roast a chicken.",
            "Where could I warm this casserole?",
            "Where can I cook a pizza?",
        ],
        &["oven"],
    ),
    (
        &[
            "I feel like picking a novel to enjoy.",
            "Where are the magazines kept?",
            "Where could I find a story for the kids?",
        ],
        &["bookshelf", "armchair"],
    ),
    (
        &[
            "My laptop battery is almost empty.",
            "Where could I plug in this charger?",
            "Where is a socket for my tablet?",
        ],
        &["desk", "nightstand"],
    ),
    (
        &[
            "Nature calls, I must find a potty.",
            "I urgently must pee.",
            "Where could I relieve myself?",
        ],
        &["toilet"],
    ),
    (
        &[
            "I would love a long soak in hot bubbles.",
            "Where could I bathe?",
            "Where could I bathe the dog?",
        ],
        &["bathtub"],
    ),
    (
        &[
            "Those leaves look dry; where is the greenery?",
            "Where are the flowers kept?",
            "The soil of the pot is dry.",
        ],
        &["plant"],
    ),
    (
        &[
            "I feel like practising my scales.",
            "Where could I compose a melody?",
            "Where could I learn a new song?",
        ],
        &["piano"],
    ),
    (
        &[
            "Where could I dispose of this wrapper?",
            "I am holding banana peel and litter.",
            "Where does rubbish belong here?",
        ],
        &["trash can"],
    ),
    (
        &[
            "How does my outfit look? I must see my reflection.",
            "Where could I fix my makeup?",
            "Is my appearance fine for the interview?",
        ],
        &["mirror"],
    ),
    (
        &[
            "Where should muddy boots be left?",
            "Where could I leave my sneakers?",
            "Where does footwear belong?",
        ],
        &["shoe rack"],
    ),
    (
        &[
            "Where should my wet jacket be left?",
            "Where could I leave this scarf and hat?",
            "Where does a raincoat belong?",
        ],
        &["coat rack"],
    ),
    (
        &[
            "Where should these invoices and receipts be archived?",
            "Where is the paperwork archived?",
            "Where are the old records kept?",
        ],
        &["filing cabinet"],
    ),
    (
        &[
            "Where should the dirty plates and mugs be cleaned?",
            "The crockery must be cleaned.",
            "Where could this saucepan be cleaned?",
        ],
        &["dishwasher", "sink"],
    ),
    (
        &[
            "I am hungry, where is supper served?",
            "Where could the family dine together?",
            "Where could we enjoy breakfast?",
        ],
        &["dining table", "kitchen island"],
    ),
    (
        &[
            "I must answer my email and finish a spreadsheet.",
            "Where could I write some code?",
            "Where can I finish my homework?",
        ],
        &["desk", "monitor", "office chair"],
    ),
    (
        &[
            "Where are my sweaters and trousers kept?",
            "Where could I find a clean shirt?",
            "Where are the garments kept?",
        ],
        &["wardrobe", "dresser"],
    ),
    (
        &[
            "My legs ache; I would like a seat.",
            "Where could I perch for a bit?",
            "Is there a seat anywhere?",
        ],
        &["sofa", "armchair", "bench", "chair"],
    ),
    (
        &[
            "I cannot see, it is too dim.",
            "It is too dark in here.",
            "Where could I illuminate this corner?",
        ],
        &["lamp"],
    ),
    (
        &[
            "Where could these tools be kept?",
            "Where could I stash these spare parts?",
            "Is there storage for these boxes?",
        ],
        &["cabinet", "dresser"],
    ),
];

/// Paraphrased activities (compositional) and the categories that make the setting.
const ACTIVITIES: &[(&str, &[&str])] = &[
    ("A peaceful corner for enjoying a novel.", &["bookshelf", "armchair", "lamp"]),
    ("Where could I unwind after a long day?", &["sofa", "armchair", "rug"]),
    ("A spot to dine with friends.", &["dining table", "kitchen island", "chair"]),
    ("Where could I focus on my spreadsheet?", &["desk", "monitor", "office chair"]),
    ("A spot to shave and brush my teeth.", &["sink", "mirror", "bathtub"]),
    ("Where would I dress before leaving the house?", &["wardrobe", "mirror", "dresser"]),
];

const PAIR_TEMPLATES: &[&str] =
    &["The {a} beside the {b}.", "The {a} alongside the {b}.", "The {a} close to the {b}."];

const ROOM_TEMPLATES: &[&str] =
    &["Which way is the {r}? Lead me there.", "Bring me inside the {r}.", "Enter the {r}."];
const ROOM_OBJECT_TEMPLATES: &[&str] =
    &["The part of the house that contains the {o}.", "Stand inside the {r} that has the {o}."];
const ROOM_WINDOW_TEMPLATE: &str = "Over by the windows of the {r}.";

const TEMPORAL: &[(&str, TimeAnchor)] = &[
    ("Where you began this trip.", TimeAnchor::Start),
    ("The spot from the very beginning.", TimeAnchor::Start),
    ("Return to your initial spot.", TimeAnchor::Start),
    ("The area you passed through lately.", TimeAnchor::Latest),
    ("Your newest memory of a spot.", TimeAnchor::Latest),
];
const MINUTES: &[f32] = &[2.0, 5.0, 8.0, 12.0, 15.0, 20.0, 25.0, 30.0];
const MINUTE_TEMPLATES: &[&str] =
    &["Wherever you were {n} min earlier.", "The spot from {n} mins previously."];

fn ids_of(scene: &Scene, categories: &[&str]) -> Vec<String> {
    scene
        .objects
        .iter()
        .filter(|o| categories.contains(&o.category.name))
        .map(|o| o.id.clone())
        .collect()
}

/// A phrase naming object `k`, with its colour when that tells it apart from the others of
/// its category; the ids of every object the phrase fits.
fn object_phrase(scene: &Scene, k: usize) -> (String, Vec<String>) {
    let o = &scene.objects[k];
    let same: Vec<&alldaynav_sim::scene::Object> =
        scene.objects.iter().filter(|p| p.category.name == o.category.name).collect();
    if same.len() == 1 {
        return (o.category.name.to_string(), vec![o.id.clone()]);
    }
    let coloured: Vec<String> =
        same.iter().filter(|p| p.colour_name == o.colour_name).map(|p| p.id.clone()).collect();
    (format!("{} {}", o.colour_name, o.category.name), coloured)
}

/// Takes `n` items from `pool` after a seeded shuffle, cycling if there are fewer, and keeps
/// texts unique (a repeated text takes the next template instead).
fn take_unique(
    pool: Vec<(String, GoalTarget)>,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(String, GoalTarget)> {
    let mut pool = pool;
    pool.shuffle(rng);
    let mut seen = BTreeSet::new();
    pool.into_iter().filter(|(t, _)| seen.insert(t.clone())).take(n).collect()
}

/// The held-out set of one scene: 20 instructions per category, deterministic per scene.
pub fn held_out_set(file: &SceneFile) -> Result<Vec<HeldOutInstruction>, JobError> {
    let scene = file.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(alldaynav_sim::generate::fingerprint(file));
    let mut out = Vec::new();
    let push = |category: &str, items: Vec<(String, GoalTarget)>, out: &mut Vec<_>| {
        for (text, target) in items {
            out.push(HeldOutInstruction {
                instruction_id: format!("{}-h{:03}", scene.name, out.len()),
                scene: scene.name.clone(),
                category: category.into(),
                text,
                target,
            });
        }
    };

    let mut objects = Vec::new();
    for k in 0..scene.objects.len() {
        let (phrase, ids) = object_phrase(&scene, k);
        for t in OBJECT_TEMPLATES {
            objects.push((t.replace("{o}", &phrase), GoalTarget::Objects { ids: ids.clone() }));
        }
    }
    push("object", take_unique(objects, PER_CATEGORY, &mut rng), &mut out);

    let mut functional = Vec::new();
    for (texts, serves) in FUNCTIONAL {
        let ids = ids_of(&scene, serves);
        if ids.is_empty() {
            continue;
        }
        for t in *texts {
            functional.push((t.to_string(), GoalTarget::Objects { ids: ids.clone() }));
        }
    }
    push("functional", take_unique(functional, PER_CATEGORY, &mut rng), &mut out);

    let mut spatial = Vec::new();
    let mut kinds: Vec<&str> = scene.rooms.iter().map(|r| r.kind.name).collect();
    kinds.sort_unstable();
    kinds.dedup();
    for kind in &kinds {
        let names: Vec<String> =
            scene.rooms.iter().filter(|r| r.kind.name == *kind).map(|r| r.name.clone()).collect();
        for t in ROOM_TEMPLATES {
            spatial.push((t.replace("{r}", kind), GoalTarget::Rooms { names: names.clone() }));
        }
        let windowed: Vec<String> = scene
            .rooms
            .iter()
            .enumerate()
            .filter(|(i, r)| r.kind.name == *kind && scene.windows.iter().any(|w| w.room == *i))
            .map(|(_, r)| r.name.clone())
            .collect();
        if !windowed.is_empty() {
            spatial.push((
                ROOM_WINDOW_TEMPLATE.replace("{r}", kind),
                GoalTarget::Rooms { names: windowed },
            ));
        }
    }
    for k in 0..scene.objects.len() {
        let (phrase, ids) = object_phrase(&scene, k);
        let mut rooms: Vec<String> = scene
            .objects
            .iter()
            .filter(|o| ids.contains(&o.id))
            .map(|o| scene.rooms[o.room].name.clone())
            .collect();
        rooms.sort();
        rooms.dedup();
        let kind = scene.rooms[scene.objects[k].room].kind.name;
        for t in ROOM_OBJECT_TEMPLATES {
            spatial.push((
                t.replace("{r}", kind).replace("{o}", &phrase),
                GoalTarget::Rooms { names: rooms.clone() },
            ));
        }
    }
    push("spatial", take_unique(spatial, PER_CATEGORY, &mut rng), &mut out);

    let mut compositional = Vec::new();
    for (text, serves) in ACTIVITIES {
        let ids = ids_of(&scene, serves);
        if !ids.is_empty() {
            compositional.push((text.to_string(), GoalTarget::Objects { ids }));
        }
    }
    for a in &scene.objects {
        for b in &scene.objects {
            let close = (a.x - b.x).hypot(a.y - b.y) <= PAIR_DISTANCE_M;
            if a.category.name == b.category.name || a.room != b.room || !close {
                continue;
            }
            // Every `a`-category object near some `b`-category object counts.
            let ids: Vec<String> = scene
                .objects
                .iter()
                .filter(|p| {
                    p.category.name == a.category.name
                        && scene.objects.iter().any(|q| {
                            q.category.name == b.category.name
                                && (p.x - q.x).hypot(p.y - q.y) <= PAIR_DISTANCE_M
                        })
                })
                .map(|p| p.id.clone())
                .collect();
            for t in PAIR_TEMPLATES {
                compositional.push((
                    t.replace("{a}", a.category.name).replace("{b}", b.category.name),
                    GoalTarget::Objects { ids: ids.clone() },
                ));
            }
        }
    }
    push("compositional", take_unique(compositional, PER_CATEGORY, &mut rng), &mut out);

    let mut temporal: Vec<(String, GoalTarget)> =
        TEMPORAL.iter().map(|(t, a)| (t.to_string(), GoalTarget::Anchor { anchor: *a })).collect();
    for m in MINUTES {
        for t in MINUTE_TEMPLATES {
            temporal.push((
                t.replace("{n}", &format!("{m}")),
                GoalTarget::Anchor { anchor: TimeAnchor::MinutesAgo { minutes: *m } },
            ));
        }
    }
    push("temporal", take_unique(temporal, PER_CATEGORY, &mut rng), &mut out);

    for cat in ["object", "functional", "spatial", "compositional", "temporal"] {
        let n = out.iter().filter(|i| i.category == cat).count();
        if n < PER_CATEGORY {
            return Err(JobError::Config(format!(
                "scene `{}` yields only {n} {cat} held-out instructions (need {PER_CATEGORY}); \
                 it needs more objects or rooms",
                scene.name
            )));
        }
    }
    Ok(out)
}

// ---- the complex ambiguous set (the paper's third hard case): each instruction fits several
// goals, hedges between them, excludes one, or names a distractor before the goal ----

/// Instructions per ambiguity kind and scene (fewer where the scene cannot make them).
pub const AMBIGUOUS_PER_KIND: usize = 10;
/// The ambiguity kinds, in the order the set interleaves them.
pub const AMBIGUOUS_KINDS: &[&str] =
    &["underspecified", "either_or", "exclusion", "distractor", "constrained"];

/// Any of several instances: the category without the colour that would tell them apart.
const UNDERSPECIFIED_TEMPLATES: &[&str] = &[
    "Any {c} suits; there ought to be several around.",
    "I don't mind which {c}, just one of them.",
    "Some {c} or other, whichever suits.",
];
/// Two candidates, either of which counts.
const EITHER_TEMPLATES: &[&str] = &[
    "I left my keys by the {a} or maybe the {b}; I honestly forget which.",
    "Perhaps the {a}, perhaps the {b}; either suits me.",
    "It was the {a}, unless it was the {b}.",
];
/// A need served by several categories, minus the one named.
const EXCLUSION_GROUPS: &[(&str, &[&str])] = &[
    (
        "A seat for my tired legs, though not the {x}.",
        &["sofa", "armchair", "bench", "chair", "office chair"],
    ),
    (
        "A surface for this tray, but not the {x}.",
        &["desk", "dining table", "coffee table", "kitchen island", "nightstand"],
    ),
    (
        "Storage for my folders, anything except the {x}.",
        &["cabinet", "dresser", "wardrobe", "bookshelf", "filing cabinet"],
    ),
    ("Somewhere to lie down, apart from the {x}.", &["bed", "sofa"]),
    ("A tap to fill this bucket, only not the {x}.", &["sink", "bathtub"]),
];
/// A distractor named before the goal.
const DISTRACTOR_TEMPLATES: &[&str] = &[
    "I walked past the {a} earlier, but now it is the {b}.",
    "Forget the {a}; I am after the {b}.",
    "Not the {a} this time, the {b}.",
];
/// An instance picked out by a room kind it is in or is not in.
const CONSTRAINED_OUTSIDE_TEMPLATES: &[&str] =
    &["A {c}, but not the one in the {k}.", "Any {c} outside the {k}."];
const CONSTRAINED_INSIDE_TEMPLATE: &str = "The {c} over in the {k}, not any other.";

/// The complex ambiguous set of one scene: up to [`AMBIGUOUS_PER_KIND`] instructions per
/// kind of [`AMBIGUOUS_KINDS`], interleaved so that any prefix mixes the kinds. Every goal
/// region holds every object that fits the words, so an ambiguous instruction has several
/// right answers rather than none.
pub fn ambiguous_set(file: &SceneFile) -> Result<Vec<HeldOutInstruction>, JobError> {
    let scene = file.validate()?;
    // Its own stream: the standard set's draws stay as they are.
    let mut rng = ChaCha8Rng::seed_from_u64(alldaynav_sim::generate::fingerprint(file) ^ 0xA3B1);
    let mut categories: Vec<&str> = scene.objects.iter().map(|o| o.category.name).collect();
    categories.sort_unstable();
    categories.dedup();

    let mut underspecified = Vec::new();
    for c in &categories {
        let ids = ids_of(&scene, &[c]);
        if ids.len() < 2 {
            continue;
        }
        for t in UNDERSPECIFIED_TEMPLATES {
            underspecified.push((t.replace("{c}", c), GoalTarget::Objects { ids: ids.clone() }));
        }
    }

    let mut either = Vec::new();
    for a in &categories {
        for b in &categories {
            if a == b {
                continue;
            }
            let ids = ids_of(&scene, &[a, b]);
            for t in EITHER_TEMPLATES {
                either.push((
                    t.replace("{a}", a).replace("{b}", b),
                    GoalTarget::Objects { ids: ids.clone() },
                ));
            }
        }
    }

    let mut exclusion = Vec::new();
    for (text, group) in EXCLUSION_GROUPS {
        let present: Vec<&str> = group.iter().copied().filter(|c| categories.contains(c)).collect();
        if present.len() < 2 {
            continue;
        }
        for x in &present {
            let rest: Vec<&str> = present.iter().copied().filter(|c| c != x).collect();
            exclusion
                .push((text.replace("{x}", x), GoalTarget::Objects { ids: ids_of(&scene, &rest) }));
        }
    }

    let mut distractor = Vec::new();
    let phrases: Vec<(String, Vec<String>)> =
        (0..scene.objects.len()).map(|k| object_phrase(&scene, k)).collect();
    for (a, (pa, _)) in phrases.iter().enumerate() {
        for (b, (pb, ids)) in phrases.iter().enumerate() {
            if scene.objects[a].category.name == scene.objects[b].category.name {
                continue;
            }
            for t in DISTRACTOR_TEMPLATES {
                distractor.push((
                    t.replace("{a}", pa).replace("{b}", pb),
                    GoalTarget::Objects { ids: ids.clone() },
                ));
            }
        }
    }

    let mut constrained = Vec::new();
    for c in &categories {
        let of_c: Vec<&alldaynav_sim::scene::Object> =
            scene.objects.iter().filter(|o| o.category.name == *c).collect();
        let mut kinds: Vec<&str> = of_c.iter().map(|o| scene.rooms[o.room].kind.name).collect();
        kinds.sort_unstable();
        kinds.dedup();
        if kinds.len() < 2 {
            continue;
        }
        for k in &kinds {
            let split = |inside: bool| -> Vec<String> {
                of_c.iter()
                    .filter(|o| (scene.rooms[o.room].kind.name == *k) == inside)
                    .map(|o| o.id.clone())
                    .collect()
            };
            for t in CONSTRAINED_OUTSIDE_TEMPLATES {
                constrained.push((
                    t.replace("{c}", c).replace("{k}", k),
                    GoalTarget::Objects { ids: split(false) },
                ));
            }
            constrained.push((
                CONSTRAINED_INSIDE_TEMPLATE.replace("{c}", c).replace("{k}", k),
                GoalTarget::Objects { ids: split(true) },
            ));
        }
    }

    let pools = [underspecified, either, exclusion, distractor, constrained];
    let mut drawn: Vec<std::vec::IntoIter<(String, GoalTarget)>> = pools
        .into_iter()
        .map(|p| take_unique(p, AMBIGUOUS_PER_KIND, &mut rng).into_iter())
        .collect();
    let mut out = Vec::new();
    loop {
        let before = out.len();
        for (kind, items) in AMBIGUOUS_KINDS.iter().zip(drawn.iter_mut()) {
            if let Some((text, target)) = items.next() {
                out.push(HeldOutInstruction {
                    instruction_id: format!("{}-a{:03}", scene.name, out.len()),
                    scene: scene.name.clone(),
                    category: (*kind).into(),
                    text,
                    target,
                });
            }
        }
        if out.len() == before {
            break;
        }
    }
    if out.len() < 3 * AMBIGUOUS_PER_KIND {
        return Err(JobError::Config(format!(
            "scene `{}` yields only {} ambiguous instructions (need {}); it needs more objects \
             of a kind in more rooms",
            scene.name,
            out.len(),
            3 * AMBIGUOUS_PER_KIND
        )));
    }
    Ok(out)
}

/// Which held-out instructions an evaluation uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InstructionSet {
    /// The 100 of [`held_out_set`]: 20 per category, in category order.
    #[default]
    Standard,
    /// The complex ambiguous ones of [`ambiguous_set`], kinds interleaved.
    Ambiguous,
}

impl InstructionSet {
    pub const ALL: [Self; 2] = [Self::Standard, Self::Ambiguous];

    pub fn name(self) -> &'static str {
        match self {
            Self::Standard => "standard",
            Self::Ambiguous => "ambiguous",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The set of `file`'s scene.
    pub fn build(self, file: &SceneFile) -> Result<Vec<HeldOutInstruction>, JobError> {
        match self {
            Self::Standard => held_out_set(file),
            Self::Ambiguous => ambiguous_set(file),
        }
    }

    /// Its file under the held-out folder: `<scene>.jsonl`, `ambiguous/<scene>.jsonl`.
    pub fn file_name(self, scene: &str) -> String {
        match self {
            Self::Standard => format!("{scene}.jsonl"),
            Self::Ambiguous => format!("ambiguous/{scene}.jsonl"),
        }
    }
}

/// Writes `DIR/<scene>.jsonl` and `DIR/ambiguous/<scene>.jsonl` for every evaluation scene
/// (S1-S5, large, dynamic).
pub fn write_held_out_sets(dir: &Path) -> Result<Vec<(String, usize)>, JobError> {
    let mut written = Vec::new();
    for name in alldaynav_sim::generate::eval_scene_names() {
        let file = alldaynav_sim::scenes::load(name)?;
        for set in InstructionSet::ALL {
            let path = dir.join(set.file_name(name));
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| io_error(parent, e))?;
            }
            let items = set.build(&file)?;
            write_jsonl(&path, &items)?;
            written.push((set.file_name(name), items.len()));
        }
    }
    Ok(written)
}

/// The committed held-out folder, `data_samples/heldout` of the source tree.
pub fn default_held_out_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data_samples/heldout")
}

/// Reads a held-out file; a line that does not parse is an error naming the line.
pub fn read_held_out(path: &Path) -> Result<Vec<HeldOutInstruction>, JobError> {
    read_jsonl(path, "a held-out instruction")
}

/// `n` instructions of `set` taken in turn from each category (in the order the categories
/// first appear), so that a short evaluation covers every kind, each with its position in
/// `set`, in set order. The position seeds the episode's start: an instruction starts at the
/// same place however many are evaluated, and all of them are the whole set in its order.
pub fn across_categories(
    set: &[HeldOutInstruction],
    n: usize,
) -> Vec<(usize, &HeldOutInstruction)> {
    let mut by_category: Vec<(&str, Vec<usize>)> = Vec::new();
    for (i, ins) in set.iter().enumerate() {
        match by_category.iter_mut().find(|(c, _)| *c == ins.category) {
            Some((_, v)) => v.push(i),
            None => by_category.push((&ins.category, vec![i])),
        }
    }
    let n = n.min(set.len());
    let longest = by_category.iter().map(|(_, v)| v.len()).max().unwrap_or(0);
    let mut chosen: Vec<usize> = (0..longest)
        .flat_map(|round| by_category.iter().filter_map(move |(_, v)| v.get(round).copied()))
        .take(n)
        .collect();
    chosen.sort_unstable();
    chosen.into_iter().map(|i| (i, &set[i])).collect()
}

/// Where the agent was when: the run's frames as (time, pose), sorted by time.
#[derive(Debug, Clone, Default)]
pub struct Trajectory(pub Vec<(i64, [f32; 3])>);

impl Trajectory {
    /// The pose at `t` (the last frame at or before it; the first frame before the start).
    pub fn at(&self, t: i64) -> Option<[f32; 3]> {
        let i = self.0.partition_point(|(ti, _)| *ti <= t);
        self.0.get(i.saturating_sub(1)).map(|(_, p)| *p)
    }
    pub fn start(&self) -> Option<i64> {
        self.0.first().map(|(t, _)| *t)
    }
    pub fn end(&self) -> Option<i64> {
        self.0.last().map(|(t, _)| *t)
    }
}

/// Decides by ground truth whether a goal pose lies in an instruction's goal region.
pub struct GroundTruthScorer {
    sim: Simulator,
    trajectory: Trajectory,
    /// "Now" for temporal anchors: the time the question is asked.
    now: i64,
}

impl GroundTruthScorer {
    /// Scores against `file` as it is at `episode` (dynamic scenes change with it).
    pub fn new(
        file: SceneFile,
        episode: u32,
        trajectory: Trajectory,
        now: i64,
    ) -> Result<Self, JobError> {
        let mut sim = Simulator::new(file, SimConfig::default())?;
        sim.set_episode(episode)?;
        Ok(Self { sim, trajectory, now })
    }

    pub fn scene(&self) -> &Scene {
        self.sim.scene()
    }

    /// What a view from `pose` shows.
    pub fn view(&self, pose: [f32; 3]) -> RenderMeta {
        self.sim.render_at(pose, true).1.unwrap_or(RenderMeta {
            room: String::new(),
            room_kind: String::new(),
            objects: Vec::new(),
            window_share: 0.0,
        })
    }

    fn room_name(&self, x: f32, y: f32) -> Option<&str> {
        let scene = self.sim.scene();
        scene.room_at(x, y).map(|i| scene.rooms[i].name.as_str())
    }

    /// The moment an anchor refers to.
    pub fn anchor_time(&self, anchor: TimeAnchor) -> Option<i64> {
        let (start, end) = (self.trajectory.start()?, self.trajectory.end()?.min(self.now));
        Some(match anchor {
            TimeAnchor::Start => start,
            TimeAnchor::Latest => end,
            TimeAnchor::MinutesAgo { minutes } => {
                (self.now - (minutes as f64 * 60e6) as i64).clamp(start, end)
            }
        })
    }

    /// Whether a goal seen from `pose` is correct for `target`.
    pub fn hit(&self, target: &GoalTarget, pose: [f32; 3]) -> bool {
        match target {
            GoalTarget::Objects { .. } => {
                self.target_share(target, pose).is_some_and(|s| s >= MIN_TARGET_SHARE)
            }
            GoalTarget::Rooms { names } => {
                self.room_name(pose[0], pose[1]).is_some_and(|r| names.iter().any(|n| n == r))
            }
            GoalTarget::Anchor { anchor } => {
                let Some(at) = self.anchor_time(*anchor).and_then(|t| self.trajectory.at(t)) else {
                    return false;
                };
                let want = self.room_name(at[0], at[1]);
                want.is_some() && want == self.room_name(pose[0], pose[1])
            }
        }
    }

    /// The largest pixel share of a target object in the view from `pose`, for object
    /// targets (`None` for rooms and anchors): how large the goal shows in a goal image.
    pub fn target_share(&self, target: &GoalTarget, pose: [f32; 3]) -> Option<f32> {
        let GoalTarget::Objects { ids } = target else { return None };
        Some(
            self.view(pose)
                .objects
                .iter()
                .filter(|o| ids.contains(&o.id))
                .map(|o| o.pixel_share)
                .fold(0.0, f32::max),
        )
    }

    /// The goal view nearest to `from` (by geodesic distance) among the scene's object
    /// viewpoints that lie in `target`'s goal region: the ground-truth goal image of the
    /// evaluation's "policy alone" figure ([`crate::nav_eval::GoalImages::GroundTruth`]).
    /// `None` when no viewpoint is in the region (a temporal anchor before any trajectory).
    pub fn nearest_goal_view(&self, target: &GoalTarget, from: [f32; 3]) -> Option<[f32; 3]> {
        self.sim.nearest_viewpoint(from, |_, p| self.hit(target, p))
    }

    /// Whether an image of `category` (a gallery goal, no pose) fits the target: only object
    /// targets can be met by a picture from elsewhere.
    pub fn category_hit(&self, target: &GoalTarget, category: &str) -> bool {
        match target {
            GoalTarget::Objects { ids } => self
                .sim
                .scene()
                .objects
                .iter()
                .any(|o| ids.contains(&o.id) && o.category.name == category),
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alldaynav_models::vlm::BuiltinVlm;
    use alldaynav_sim::vocab::{CATEGORIES, COLOURS, ROOM_KINDS, SIZES};

    /// Words any English sentence needs; both sides may use them.
    const FUNCTION_WORDS: &[&str] = &[
        "the", "a", "an", "to", "of", "in", "on", "at", "for", "with", "and", "i", "you", "me",
        "my", "it", "is", "are", "there", "that", "this", "some", "your",
    ];

    /// Object, colour, size and room names: the things instructions are about.
    fn slot_words() -> BTreeSet<String> {
        let mut s = BTreeSet::new();
        let names = CATEGORIES
            .iter()
            .map(|c| c.name)
            .chain(ROOM_KINDS.iter().map(|r| r.name))
            .chain(COLOURS.iter().map(|c| c.0))
            .chain(SIZES.iter().map(|c| c.0))
            .chain(["window", "windows"]);
        for n in names {
            s.extend(n.split(' ').map(str::to_string));
        }
        s
    }

    fn content_words(text: &str, slots: &BTreeSet<String>) -> BTreeSet<String> {
        text.to_ascii_lowercase()
            .split(|c: char| !c.is_ascii_alphabetic() && c != '\'')
            .filter(|w| !w.is_empty() && !FUNCTION_WORDS.contains(w) && !slots.contains(*w))
            .filter(|w| w.parse::<f32>().is_err())
            .map(str::to_string)
            .collect()
    }

    /// Everything the generator can say about a scene: its instructions over captions of
    /// many views of it.
    fn generator_output(file: &SceneFile) -> Vec<String> {
        let sim = Simulator::new(file.clone(), SimConfig::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let vlm = BuiltinVlm::new();
        let captions: Vec<String> = (0..300)
            .map(|i| {
                let (_, meta) = sim.render_at(sim.random_pose(&mut rng), true);
                alldaynav_models::vlm::caption_from_meta(&meta.unwrap(), i)
            })
            .collect();
        vlm.write_instructions(&captions, 10_000).into_iter().map(|i| i.text).collect()
    }

    #[test]
    fn a_short_evaluation_takes_every_category_in_turn() {
        let file = alldaynav_sim::scenes::load("S1").unwrap();
        let set = held_out_set(&file).unwrap();
        let twenty = across_categories(&set, 20);
        let mut counts = std::collections::BTreeMap::new();
        for (_, ins) in &twenty {
            *counts.entry(ins.category.as_str()).or_insert(0) += 1;
        }
        assert_eq!(counts.len(), 5, "{counts:?}");
        assert!(counts.values().all(|&c| c == 4), "{counts:?}");
        assert!(twenty.windows(2).all(|w| w[0].0 < w[1].0), "in set order");
        assert!(twenty.iter().all(|(i, ins)| set[*i].instruction_id == ins.instruction_id));
        let all: Vec<usize> = across_categories(&set, 1000).iter().map(|(i, _)| *i).collect();
        assert_eq!(all, (0..set.len()).collect::<Vec<_>>(), "all of them: the set in its order");
        assert_eq!(across_categories(&set, 3).len(), 3);
    }

    #[test]
    fn held_out_vocabulary_is_disjoint() {
        let slots = slot_words();
        for name in alldaynav_sim::generate::eval_scene_names() {
            let file = alldaynav_sim::scenes::load(name).unwrap();
            let generated = generator_output(&file);
            let gen_words: BTreeSet<String> =
                generated.iter().flat_map(|t| content_words(t, &slots)).collect();
            let set = held_out_set(&file).unwrap();
            assert_eq!(set.len(), 5 * PER_CATEGORY);
            let mut bad = Vec::new();
            for h in set.iter().chain(&ambiguous_set(&file).unwrap()) {
                assert!(!generated.contains(&h.text), "{name}: `{}` is a generator text", h.text);
                let shared: Vec<String> =
                    content_words(&h.text, &slots).intersection(&gen_words).cloned().collect();
                if !shared.is_empty() {
                    bad.push(format!("`{}` shares {shared:?}", h.text));
                }
            }
            assert!(bad.is_empty(), "{name}: with the generator:\n{}", bad.join("\n"));
        }
    }

    #[test]
    fn committed_sets_equal_a_fresh_generation() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data_samples/heldout");
        for name in alldaynav_sim::generate::eval_scene_names() {
            let file = alldaynav_sim::scenes::load(name).unwrap();
            for set in InstructionSet::ALL {
                let committed = read_held_out(&dir.join(set.file_name(name))).unwrap();
                assert_eq!(
                    committed,
                    set.build(&file).unwrap(),
                    "{name} ({}): run `alldaynav heldout write`",
                    set.name()
                );
            }
        }
    }

    /// The ambiguous set: kinds interleaved, every region names real objects, and each kind's
    /// region is what its words say (several instances; both of an either-or; not the
    /// excluded category; inside or outside the named room kind; the goal, not the
    /// distractor).
    #[test]
    fn ambiguous_regions_fit_their_words() {
        for name in alldaynav_sim::generate::eval_scene_names() {
            let file = alldaynav_sim::scenes::load(name).unwrap();
            let scene = file.validate().unwrap();
            let set = ambiguous_set(&file).unwrap();
            assert!(set.len() >= 3 * AMBIGUOUS_PER_KIND, "{name}: {} instructions", set.len());
            let kinds: BTreeSet<&str> = set.iter().take(5).map(|i| i.category.as_str()).collect();
            assert!(kinds.len() >= 3, "{name}: the first five are not interleaved: {kinds:?}");
            let by_id = |id: &str| scene.objects.iter().find(|o| o.id == id).unwrap();
            let named = |text: &str, c: &str| {
                text.contains(&format!("the {c} "))
                    || text.contains(&format!("the {c};"))
                    || text.contains(&format!("the {c}."))
                    || text.contains(&format!("the {c},"))
            };
            for ins in &set {
                let GoalTarget::Objects { ids } = &ins.target else {
                    panic!("{}: not an object region", ins.text)
                };
                assert!(!ids.is_empty(), "{}: empty region", ins.text);
                let cats: BTreeSet<&str> = ids.iter().map(|i| by_id(i).category.name).collect();
                match ins.category.as_str() {
                    "underspecified" => {
                        assert!(ids.len() >= 2 && cats.len() == 1, "{}: {ids:?}", ins.text);
                        let c = cats.iter().next().unwrap();
                        assert!(ins.text.contains(c), "{}", ins.text);
                    }
                    "either_or" => {
                        assert_eq!(cats.len(), 2, "{}: {cats:?}", ins.text);
                        assert!(cats.iter().all(|c| named(&ins.text, c)), "{}: {cats:?}", ins.text);
                    }
                    "exclusion" => {
                        assert!(
                            cats.iter().all(|c| !named(&ins.text, c)),
                            "{}: the excluded category is in the region {cats:?}",
                            ins.text
                        );
                    }
                    "distractor" => {
                        assert_eq!(cats.len(), 1, "{}", ins.text);
                        let c = cats.iter().next().unwrap();
                        // The goal comes last in every template.
                        assert!(
                            ins.text.trim_end_matches('.').ends_with(c),
                            "{}: region {c}",
                            ins.text
                        );
                    }
                    "constrained" => {
                        assert_eq!(cats.len(), 1, "{}", ins.text);
                        let inside = ins.text.contains("not any other");
                        let kind = room_kinds_in(&scene)
                            .into_iter()
                            .find(|k| ins.text.contains(&format!("the {k}")))
                            .unwrap_or_else(|| panic!("{}: no room kind", ins.text));
                        for id in ids {
                            let o = by_id(id);
                            assert_eq!(
                                scene.rooms[o.room].kind.name == kind,
                                inside,
                                "{}: {id} in {}",
                                ins.text,
                                scene.rooms[o.room].name
                            );
                        }
                    }
                    other => panic!("unknown kind {other}"),
                }
            }
        }
    }

    /// Room kinds of a scene, longest first (so "living room" is found before "room").
    fn room_kinds_in(scene: &Scene) -> Vec<&'static str> {
        let mut k: Vec<&'static str> = scene.rooms.iter().map(|r| r.kind.name).collect();
        k.sort_unstable();
        k.dedup();
        k.sort_by_key(|s| std::cmp::Reverse(s.len()));
        k
    }

    #[test]
    fn ground_truth_regions() {
        let file = alldaynav_sim::scenes::load("S1").unwrap();
        let sim = Simulator::new(file.clone(), SimConfig::default()).unwrap();
        let traj = Trajectory(vec![(0, [1.5, 2.0, 0.0]), (600_000_000, [7.0, 1.5, 0.0])]);
        let scorer = GroundTruthScorer::new(file, 0, traj, 600_000_000).unwrap();
        let k = 0;
        let vp = sim.viewpoint(k).unwrap();
        let id = sim.scene().objects[k].id.clone();
        let target = GoalTarget::Objects { ids: vec![id] };
        assert!(scorer.hit(&target, [vp.x, vp.y, vp.yaw]));
        // Facing away from it.
        assert!(!scorer.hit(&target, [vp.x, vp.y, vp.yaw + std::f32::consts::PI]));
        let start = GoalTarget::Anchor { anchor: TimeAnchor::Start };
        assert!(scorer.hit(&start, [2.0, 3.0, 1.0]));
        assert!(!scorer.hit(&start, [7.0, 1.5, 0.0]));
        let latest = GoalTarget::Anchor { anchor: TimeAnchor::Latest };
        assert!(scorer.hit(&latest, [8.0, 2.0, 0.0]));
        let ago = GoalTarget::Anchor { anchor: TimeAnchor::MinutesAgo { minutes: 9.0 } };
        assert!(scorer.hit(&ago, [2.0, 3.0, 1.0]), "9 min before 10 min is the first frame");
        let rooms = GoalTarget::Rooms { names: vec!["bedroom".into()] };
        assert!(scorer.hit(&rooms, [7.0, 1.5, 0.0]) && !scorer.hit(&rooms, [1.0, 1.0, 0.0]));
    }

    #[test]
    fn ground_truth_goal_views_lie_in_their_regions() {
        let file = alldaynav_sim::scenes::load("S1").unwrap();
        let traj = Trajectory(vec![(0, [1.5, 2.0, 0.0]), (600_000_000, [7.0, 1.5, 0.0])]);
        let scorer = GroundTruthScorer::new(file.clone(), 0, traj, 600_000_000).unwrap();
        let from = [1.5, 2.0, 0.0];
        let mut checked = 0;
        for ins in held_out_set(&file).unwrap() {
            let Some(p) = scorer.nearest_goal_view(&ins.target, from) else { continue };
            assert!(
                scorer.hit(&ins.target, p),
                "{}: {p:?} is outside its region",
                ins.instruction_id
            );
            checked += 1;
        }
        assert!(checked >= 90, "only {checked} of 100 instructions have a goal view");
    }
}
