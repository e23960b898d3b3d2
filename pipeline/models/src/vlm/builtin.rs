//! The built-in VLM for the simulator. Captions come from the renderer's ground truth of the
//! frame (room, salient objects with their attributes, where they are in view, simple
//! relations), phrased in several ways; instruction writing and selection work from the
//! caption text alone, never from the scene.

use async_trait::async_trait;

use alldaynav_sim::render::{RenderMeta, VisibleObject};
use alldaynav_sim::vocab::{CATEGORIES, COLOURS, ROOM_KINDS};

use serde::{Deserialize, Serialize};

use super::lexicon::{
    NEEDS, NUMBER_WORDS, Need, RECENT_CUES, START_CUES, canonical, has_cue, words,
};
use super::{InstructionCategory, MemoryChoice, Selection, Vlm, VlmFrame, VlmInstruction};
use crate::ModelError;

/// Objects smaller than this share of the frame are not mentioned.
const MIN_SHARE: f32 = 0.01;
/// At most this many objects per caption.
const MAX_OBJECTS: usize = 3;

/// What people need, and the categories that serve it (the functional instructions).
pub(crate) const AFFORDANCES: &[(&str, &[&str])] = &[
    ("I need to wash my hands", &["sink"]),
    ("I want to take a nap", &["bed", "sofa"]),
    ("I need to print a document", &["printer"]),
    ("I want something cold to drink", &["fridge"]),
    ("I want to watch the news", &["tv"]),
    ("I need to do the laundry", &["washing machine", "laundry basket"]),
    ("I need to bake a cake", &["oven"]),
    ("I want to read a book", &["bookshelf", "armchair"]),
    ("I need to charge my phone", &["desk", "nightstand"]),
    ("I need the toilet", &["toilet"]),
    ("I want to take a bath", &["bathtub"]),
    ("I need to water the plants", &["plant"]),
    ("I want to play some music", &["piano"]),
    ("I need to throw something away", &["trash can"]),
    ("I want to check my hair", &["mirror"]),
    ("I need to put my shoes away", &["shoe rack"]),
    ("I want to hang up my coat", &["coat rack"]),
    ("I need to file some papers", &["filing cabinet"]),
    ("I need to load the dishes", &["dishwasher"]),
    ("I want to sit down and eat", &["dining table", "kitchen island"]),
    ("I need to work on the computer", &["monitor", "desk", "office chair"]),
    ("I need a place to put my clothes", &["wardrobe", "dresser"]),
    ("I want to sit down for a while", &["sofa", "armchair", "bench", "chair"]),
    ("I need more light", &["lamp"]),
    ("I need somewhere to store things", &["cabinet", "dresser"]),
];

/// Places for an activity (the compositional instructions).
pub(crate) const SETTINGS: &[(&str, &[&str])] = &[
    ("a quiet place to read", &["bookshelf", "armchair", "lamp"]),
    ("somewhere comfortable to relax", &["sofa", "armchair", "rug"]),
    ("a place to have a meal", &["dining table", "kitchen island", "chair"]),
    ("a place to get some work done", &["desk", "monitor", "office chair"]),
    ("somewhere to freshen up", &["sink", "mirror", "bathtub"]),
    ("a place to get ready in the morning", &["wardrobe", "mirror", "dresser"]),
];

fn hash(s: &str) -> u64 {
    // FNV-1a: stable across runs and platforms (a caption's phrasing depends on it).
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

fn position(o: &VisibleObject) -> &'static str {
    if o.centre_x < 0.36 {
        "on the left"
    } else if o.centre_x > 0.64 {
        "on the right"
    } else {
        "ahead"
    }
}

fn distance(o: &VisibleObject) -> &'static str {
    if o.distance < 1.3 {
        "close by"
    } else if o.distance > 3.2 {
        "in the distance"
    } else {
        ""
    }
}

fn noun(o: &VisibleObject) -> String {
    if o.size == "medium" {
        format!("{} {}", o.colour, o.category)
    } else {
        format!("{} {} {}", o.size, o.colour, o.category)
    }
}

fn article(phrase: &str) -> &'static str {
    if phrase.starts_with(['a', 'e', 'i', 'o', 'u']) { "an" } else { "a" }
}

fn with_article(phrase: &str) -> String {
    format!("{} {phrase}", article(phrase))
}

fn placed(o: &VisibleObject) -> String {
    let d = distance(o);
    let n = with_article(&noun(o));
    if d.is_empty() { format!("{n} {}", position(o)) } else { format!("{n} {} {d}", position(o)) }
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

fn join(items: &[String]) -> String {
    match items.len() {
        0 => String::new(),
        1 => items[0].clone(),
        n => format!("{} and {}", items[..n - 1].join(", "), items[n - 1]),
    }
}

/// A caption of a frame from its ground truth; `variant` picks the phrasing (the built-in
/// VLM derives it from the frame, training draws it at random).
pub fn caption_from_meta(meta: &RenderMeta, variant: u64) -> String {
    let objects: Vec<&VisibleObject> =
        meta.objects.iter().filter(|o| o.pixel_share >= MIN_SHARE).take(MAX_OBJECTS).collect();
    let room = meta.room_kind.as_str();
    let window = if meta.window_share > 0.12 {
        " with a large window"
    } else if meta.window_share > 0.03 {
        " with a window"
    } else {
        ""
    };
    if objects.is_empty() {
        return match variant % 3 {
            0 => format!("A bare wall of the {room}{window}."),
            1 => format!("An empty corner of the {room}{window}."),
            _ => format!("Nothing but walls in the {room}{window}."),
        };
    }
    let parts: Vec<String> = objects.iter().map(|o| placed(o)).collect();
    // A relation between the two largest objects when they are apart in the view.
    let relation = if objects.len() >= 2 && (objects[0].centre_x - objects[1].centre_x).abs() > 0.2
    {
        let (l, r) = if objects[0].centre_x < objects[1].centre_x {
            (objects[0], objects[1])
        } else {
            (objects[1], objects[0])
        };
        Some(format!("the {} is to the left of the {}", noun(l), noun(r)))
    } else {
        None
    };
    let rel = relation.map(|r| format!("; {r}")).unwrap_or_default();
    match variant % 4 {
        0 => format!("A {room}{window}; {}{rel}.", join(&parts)),
        1 => format!("{} in the {room}{window}{rel}.", capitalise(&join(&parts))),
        2 => format!("View of the {room}{window}: {}{rel}.", join(&parts)),
        _ => format!("In the {room}{window}, {}{rel}.", join(&parts)),
    }
}

/// Parsed content of a caption: room kinds, objects as (colour or "", category), window.
#[derive(Debug, Default, Clone, PartialEq)]
pub(crate) struct CaptionFacts {
    pub rooms: Vec<&'static str>,
    pub objects: Vec<(String, &'static str)>,
    /// Byte offset just past each object's first mention in the lower-case text.
    pub ends: Vec<usize>,
    pub window: bool,
}

/// Categories mentioned in lower-case text, longest names first so "office chair" is not
/// also a "chair"; with the colour word just before each, if any.
pub(crate) fn facts(text: &str) -> CaptionFacts {
    let lower = text.to_ascii_lowercase();
    let mut taken = vec![false; lower.len()];
    let mut cats: Vec<&'static str> = CATEGORIES.iter().map(|c| c.name).collect();
    cats.sort_by_key(|c| std::cmp::Reverse(c.len()));
    let mut found: Vec<(usize, String, &'static str, usize)> = Vec::new();
    for cat in cats {
        let mut from = 0;
        while let Some(off) = lower[from..].find(cat) {
            let at = from + off;
            let end = at + cat.len();
            from = end;
            let word_start = at == 0 || !lower.as_bytes()[at - 1].is_ascii_alphabetic();
            let word_end = end >= lower.len()
                || !lower.as_bytes()[end].is_ascii_alphabetic()
                || lower[end..].starts_with('s');
            if !word_start || !word_end || taken[at..end].iter().any(|t| *t) {
                continue;
            }
            taken[at..end].iter_mut().for_each(|t| *t = true);
            let before: Vec<&str> = lower[..at].split_whitespace().rev().take(2).collect();
            let colour = before
                .iter()
                .find_map(|w| COLOURS.iter().find(|(c, _)| c == w).map(|(c, _)| c.to_string()))
                .unwrap_or_default();
            found.push((at, colour, cat, end));
        }
    }
    found.sort_by_key(|f| f.0);
    // A relation clause names objects again: keep each (colour, category) once.
    let (mut objects, mut ends): (Vec<(String, &'static str)>, Vec<usize>) = Default::default();
    for (_, c, k, end) in found {
        if !objects.iter().any(|(c2, k2)| *c2 == c && *k2 == k) {
            objects.push((c, k));
            ends.push(end);
        }
    }
    let mut rooms: Vec<&'static str> = Vec::new();
    for k in ROOM_KINDS {
        if lower.contains(k.name) && !rooms.contains(&k.name) {
            rooms.push(k.name);
        }
    }
    // "living room" also contains "room"; no kind is a substring of another, so no clash.
    CaptionFacts { rooms, objects, ends, window: lower.contains("window") }
}

/// Turns the selector's evidence scores into a calibrated confidence, in two steps:
/// 1. the share of the choice's group in a softmax at `temperature` over the entries plus a
///    "none of these" option worth `null_score` (and ln n, so an instruction that nothing in
///    memory matches gets a small share however large the memory); the group is the entries
///    within `tie_margin` of the best (they show the same evidence, or for temporal cues
///    nearly the same moment, so they stand or fall together);
/// 2. Platt scaling: `sigmoid(a * logit(share) + b * best_score + c)`, because how often a
///    choice is right depends on how much evidence it has as well as how it compares.
///
/// Fitted by the jobs crate's `SelectorCalibrationJob` (`alldaynav eval selector`) on
/// generated training scenes, never the evaluation scenes; the defaults are its result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelectorCalibration {
    pub temperature: f32,
    pub null_score: f32,
    pub tie_margin: f32,
    pub platt_share: f32,
    pub platt_score: f32,
    pub platt_bias: f32,
}

impl Default for SelectorCalibration {
    fn default() -> Self {
        FITTED_CALIBRATION
    }
}

/// `alldaynav eval selector` (8 training scenes, 200 expert episodes each, 800 instructions;
/// see BENCHMARKS.md).
const FITTED_CALIBRATION: SelectorCalibration = SelectorCalibration {
    temperature: 0.25,
    null_score: 0.0,
    tie_margin: 0.5,
    platt_share: 0.47400516,
    platt_score: -0.22082362,
    platt_bias: 0.018959649,
};

/// What the calibration reads from a score vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreFeatures {
    pub index: usize,
    pub best_score: f32,
    /// logit of the group's share (step 1), clamped to +-12.
    pub share_logit: f32,
}

impl SelectorCalibration {
    /// Step 1: the chosen entry (best score, lowest index on ties) and its group's share.
    pub fn features(&self, scores: &[f32]) -> Option<ScoreFeatures> {
        let (index, max) = scores
            .iter()
            .copied()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))?;
        let t = self.temperature.max(1e-3);
        // Everything relative to the best score, so nothing overflows.
        let (mut group, mut rest) = (0.0f64, 0.0f64);
        for s in scores {
            let w = (((s - max) / t) as f64).exp();
            if max - s <= self.tie_margin + 1e-4 {
                group += w;
            } else {
                rest += w;
            }
        }
        let null = (((self.null_score - max) / t) as f64 + (scores.len() as f64).ln()).exp();
        let share = (group / (group + rest + null)).clamp(1e-6, 1.0 - 1e-6);
        let share_logit = ((share / (1.0 - share)).ln() as f32).clamp(-12.0, 12.0);
        Some(ScoreFeatures { index, best_score: max, share_logit })
    }

    /// Step 2: the calibrated confidence of a choice.
    pub fn confidence(&self, f: &ScoreFeatures) -> f32 {
        let z =
            self.platt_share * f.share_logit + self.platt_score * f.best_score + self.platt_bias;
        1.0 / (1.0 + (-z).exp())
    }

    /// The chosen entry and its calibrated confidence.
    pub fn select(&self, scores: &[f32]) -> Option<Selection> {
        let f = self.features(scores)?;
        Some(Selection { index: f.index, confidence: self.confidence(&f) })
    }
}

/// The built-in VLM. Deterministic.
#[derive(Debug, Default, Clone)]
pub struct BuiltinVlm {
    calibration: SelectorCalibration,
}

impl BuiltinVlm {
    pub fn new() -> Self {
        Self::default()
    }

    /// With another confidence calibration (the fitting job tries many).
    pub fn with_calibration(calibration: SelectorCalibration) -> Self {
        Self { calibration }
    }

    pub fn calibration(&self) -> SelectorCalibration {
        self.calibration
    }

    /// Instructions from captions alone, cycling through the five categories; the same
    /// captions give the same instructions. Duplicates are dropped.
    pub fn write_instructions(&self, captions: &[String], n: usize) -> Vec<VlmInstruction> {
        let all: Vec<CaptionFacts> = captions.iter().map(|c| facts(c)).collect();
        let mut by_cat: Vec<Vec<String>> = vec![Vec::new(); 5];
        let push = |v: &mut Vec<String>, s: String| {
            if !v.contains(&s) {
                v.push(s);
            }
        };
        let mut categories_seen: Vec<&'static str> = Vec::new();
        for f in &all {
            for (colour, cat) in &f.objects {
                if !categories_seen.contains(cat) {
                    categories_seen.push(cat);
                }
                let obj =
                    if colour.is_empty() { cat.to_string() } else { format!("{colour} {cat}") };
                push(&mut by_cat[0], format!("go to the {obj}"));
                push(&mut by_cat[2], format!("the room with the {obj}"));
            }
            for r in &f.rooms {
                push(&mut by_cat[2], format!("go to the {r}"));
                if f.window {
                    push(&mut by_cat[2], format!("the {r} with the window"));
                }
            }
            if f.objects.len() >= 2 {
                let a = &f.objects[0];
                let b = &f.objects[1];
                if a.1 != b.1 {
                    push(&mut by_cat[3], format!("the {} next to the {}", a.1, b.1));
                }
            }
        }
        for (need, cats) in AFFORDANCES {
            if cats.iter().any(|c| categories_seen.contains(c)) {
                push(&mut by_cat[1], need.to_string());
            }
        }
        for (place, cats) in SETTINGS {
            if cats.iter().filter(|c| categories_seen.contains(c)).count() >= 1 {
                push(&mut by_cat[3], place.to_string());
            }
        }
        for t in [
            "the place seen at the start",
            "go back to the place you saw most recently",
            "the place you visited a few minutes ago",
        ] {
            push(&mut by_cat[4], t.to_string());
        }
        for cat in categories_seen.iter().take(4) {
            push(&mut by_cat[4], format!("the {cat} you saw first"));
            push(&mut by_cat[4], format!("the {cat} you saw most recently"));
        }
        let mut rooms_seen: Vec<&'static str> = all.iter().flat_map(|f| f.rooms.clone()).collect();
        rooms_seen.dedup();
        for r in rooms_seen.iter().take(3) {
            push(&mut by_cat[4], format!("the {r} you visited first"));
        }
        for n in [1, 2, 5, 10, 15, 20] {
            push(&mut by_cat[4], format!("the place you visited {n} minutes ago"));
        }
        // Round-robin over the categories, so any n is spread evenly.
        let mut out = Vec::with_capacity(n);
        let mut cursor = [0usize; 5];
        while out.len() < n {
            let before = out.len();
            for (k, cat) in InstructionCategory::ALL.iter().enumerate() {
                if out.len() >= n {
                    break;
                }
                if let Some(text) = by_cat[k].get(cursor[k]) {
                    cursor[k] += 1;
                    out.push(VlmInstruction { category: *cat, text: text.clone() });
                }
            }
            if out.len() == before {
                break;
            }
        }
        out
    }

    /// The evidence score of every entry for the instruction, from text alone: objects asked
    /// for by name (synonyms mapped) with their colour, the categories that serve a need or
    /// an activity the instruction voices, rooms, windows, and temporal cues against the
    /// entries' timestamps.
    pub fn scores(&self, instruction: &str, entries: &[MemoryChoice], now: i64) -> Vec<f32> {
        self.evidence(instruction, entries, now).0
    }

    /// [`Self::scores`], and the object categories the instruction wants (named, or serving
    /// a need or an activity it voices).
    fn evidence(
        &self,
        instruction: &str,
        entries: &[MemoryChoice],
        now: i64,
    ) -> (Vec<f32>, Vec<&'static str>) {
        let (asked, ruled_out) = split_negated(instruction);
        let canon = canonical(&asked);
        let ws = words(&canon);
        let want = facts(&canon);
        let unwanted = facts(&canonical(&ruled_out));
        let mut wanted: Vec<(&'static str, f32)> =
            want.objects.iter().map(|(_, c)| (*c, 3.0)).collect();
        let needs: Vec<&Need> =
            NEEDS.iter().filter(|n| n.cues.iter().any(|c| has_cue(&ws, c))).collect();
        tracing::debug!(instruction, needs = ?needs.iter().map(|n| n.name).collect::<Vec<_>>(), objects = ?want.objects, rooms = ?want.rooms, ruled_out = ?unwanted.objects, "selector query");
        for need in needs {
            {
                for (rank, c) in need.serves.iter().enumerate() {
                    let w = 2.5 - 0.5 * rank as f32;
                    match wanted.iter_mut().find(|(k, _)| k == c) {
                        Some(e) => e.1 = e.1.max(w),
                        None => wanted.push((c, w)),
                    }
                }
            }
        }
        // "Anything except the bookshelf": what is ruled out is not wanted, even where a need
        // would serve it, and an entry that shows it counts against.
        wanted.retain(|(c, _)| !unwanted.objects.iter().any(|(_, u)| u == c));
        let large_window = canon.contains("large window") || canon.contains("big window");
        let temporal = temporal_bonus(&canonical(instruction), entries, now);
        let scores = entries
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let f = facts(&e.caption);
                let mut s = 0.0;
                for (cat, w) in &wanted {
                    if let Some((colour, _)) = f.objects.iter().find(|(_, c)| c == cat) {
                        s += w;
                        let asked = want.objects.iter().find(|(_, c)| c == cat).map(|(c, _)| c);
                        if let Some(asked) = asked.filter(|c| !c.is_empty()) {
                            s += if asked == colour { 1.5 } else { -1.5 };
                        }
                    }
                }
                for r in &want.rooms {
                    if f.rooms.contains(r) {
                        s += 2.0;
                    }
                }
                for (_, u) in &unwanted.objects {
                    if f.objects.iter().any(|(_, c)| c == u) {
                        s -= NEGATED_PENALTY;
                    }
                }
                for r in &unwanted.rooms {
                    if f.rooms.contains(r) {
                        s -= NEGATED_PENALTY;
                    }
                }
                if want.window && f.window {
                    s += 1.5;
                    if large_window && e.caption.contains("large window") {
                        s += 0.5;
                    }
                }
                if let Some(t) = &temporal {
                    s += t[i];
                }
                s
            })
            .collect();
        (scores, wanted.iter().map(|(c, _)| *c).collect())
    }

    /// The best entry and its calibrated confidence.
    /// Among entries with the best evidence, the one where the wanted object is the subject
    /// ([`prominence`]); the confidence is the evidence's alone, so the calibration is
    /// untouched.
    pub fn choose(
        &self,
        instruction: &str,
        entries: &[MemoryChoice],
        now: i64,
    ) -> Option<Selection> {
        let (scores, wanted) = self.evidence(instruction, entries, now);
        let mut sel = self.calibration.select(&scores)?;
        let best = scores[sel.index];
        let subject = |i: usize| {
            let f = facts(&entries[i].caption);
            wanted
                .iter()
                .filter_map(|cat| {
                    let rank = f.objects.iter().position(|(_, c)| c == cat)?;
                    Some(prominence(&entries[i].caption, f.ends[rank], rank))
                })
                .fold(0.0f32, f32::max)
        };
        let mut top = subject(sel.index);
        for (i, score) in scores.iter().enumerate() {
            // Strictly more prominent, so ties stay with the lowest index.
            if (score - best).abs() <= 1e-4 && i != sel.index {
                let p = subject(i);
                if p > top {
                    (top, sel.index) = (p, i);
                }
            }
        }
        Some(sel)
    }
}

/// What an entry loses for showing an object or a room the instruction rules out.
const NEGATED_PENALTY: f32 = 2.0;

/// How much an entry's caption makes `category` the subject of the view, in [0, 1]: named
/// first (captions list objects largest first), close by rather than in the distance, and
/// ahead rather than to a side. Among entries that all show the object, the goal image
/// should be the one where it is largest: a keyframe where it is a speck in the distance
/// puts the goal view where the object is barely in view. Only breaks ties of evidence
/// ([`BuiltinVlm::choose`]).
/// `mention_end` is the byte offset just past the object's first mention (as
/// [`facts`] finds it: "office chair" is not a "chair") and `rank` its place in the caption's
/// list of objects.
fn prominence(caption: &str, mention_end: usize, rank: usize) -> f32 {
    let lower = caption.to_ascii_lowercase();
    // The words after the object's first mention, up to the next item of the list.
    let rest = lower.get(mention_end..).unwrap_or("");
    let end = [",", ";", ".", " and "]
        .iter()
        .filter_map(|sep| rest.find(sep))
        .min()
        .unwrap_or(rest.len());
    let after = &rest[..end];
    let first = 1.0 / (1 + rank) as f32;
    let near = if after.contains("close by") {
        1.0
    } else if after.contains("in the distance") {
        0.0
    } else {
        0.5
    };
    let ahead = if after.contains("ahead") { 1.0 } else { 0.0 };
    (0.4 * first + 0.4 * near + 0.2 * ahead).clamp(0.0, 1.0)
}

/// Words that rule out what follows them, to the end of the clause.
const NEGATION_CUES: &[&str] = &[
    "not",
    "except",
    "apart from",
    "other than",
    "rather than",
    "instead of",
    "forget",
    "without",
    "outside",
    "anything but",
    "avoid",
    "besides",
    "excluding",
];

/// An instruction split into what it asks for and what it rules out: within each clause
/// (split at `,;.!?` and at "but"), the words from a negation cue on are ruled out.
/// "A lamp, but not the one in the office" asks for a lamp and rules out the office.
fn split_negated(instruction: &str) -> (String, String) {
    let lower = instruction.to_ascii_lowercase();
    let (mut asked, mut ruled_out) = (Vec::new(), Vec::new());
    for clause in lower.split([',', ';', '.', '!', '?']) {
        for part in format!(" {clause} ").split(" but ") {
            let ws = words(part);
            let cut = (0..ws.len()).find(|&i| {
                NEGATION_CUES.iter().any(|cue| {
                    let c: Vec<&str> = cue.split(' ').collect();
                    ws[i..].len() >= c.len()
                        && ws[i..i + c.len()].iter().zip(&c).all(|(w, c)| w == c)
                })
            });
            let cut = cut.unwrap_or(ws.len());
            asked.push(ws[..cut].join(" "));
            ruled_out.push(ws[cut..].join(" "));
        }
    }
    let join =
        |v: Vec<String>| v.into_iter().filter(|s| !s.is_empty()).collect::<Vec<_>>().join(" , ");
    (join(asked), join(ruled_out))
}

/// When an instruction refers to, in microseconds on the entries' clock, if it says.
#[derive(Debug, Clone, Copy, PartialEq)]
enum When {
    Start,
    Latest,
    /// A moment, with the tolerance around it.
    At {
        t: f64,
        tolerance: f64,
    },
}

/// Seconds per unit word.
fn unit_seconds(w: &str) -> Option<f64> {
    let w = w.trim_end_matches('s');
    match w {
        "sec" | "second" => Some(1.0),
        "min" | "minute" => Some(60.0),
        "hour" | "hr" | "h" => Some(3600.0),
        _ => None,
    }
}

fn number(w: &str) -> Option<f64> {
    NUMBER_WORDS.iter().find(|(n, _)| *n == w).map(|(_, v)| *v).or_else(|| w.parse().ok())
}

/// Parses the time an instruction refers to: "at the start", "most recently", "N minutes
/// ago / earlier / before / back", "half an hour ago", "N minutes into the run" (from the
/// earliest entry) and clock times "at 14:05" (UTC, against the timestamps' time of day).
fn when(lower: &str, entries: &[MemoryChoice], now: i64) -> Option<When> {
    let ws = words(lower);
    let min_t = entries.iter().map(|e| e.timestamp_micros).min()? as f64;
    for (i, w) in ws.iter().enumerate() {
        // Clock time: "at 14:05" or "14:05".
        if let Some((h, m)) = w.split_once(':')
            && let (Ok(h), Ok(m)) = (h.parse::<u32>(), m.parse::<u32>())
            && h < 24
            && m < 60
        {
            let day = 86_400e6;
            let want = (h as f64 * 3600.0 + m as f64 * 60.0) * 1e6;
            // The latest moment at or before now with that time of day.
            let now_f = now as f64;
            let mut t = (now_f / day).floor() * day + want;
            if t > now_f {
                t -= day;
            }
            return Some(When::At { t, tolerance: 120e6 });
        }
        let Some(unit) = unit_seconds(w) else { continue };
        let count = if i >= 1 { number(&ws[i - 1]) } else { None };
        let count = match (i >= 2, count) {
            (true, _) if ws[i - 1] == "an" && ws[i - 2] == "half" => 0.5,
            (_, Some(c)) => c,
            _ => continue,
        };
        let span = count * unit * 1e6;
        let tolerance = (0.3 * span).max(30e6);
        let after = ws.get(i + 1).map(String::as_str);
        if matches!(after, Some("ago" | "earlier" | "before" | "back" | "previously")) {
            return Some(When::At { t: now as f64 - span, tolerance });
        }
        if after == Some("into") {
            return Some(When::At { t: min_t + span, tolerance });
        }
    }
    if START_CUES.iter().any(|c| has_cue(&ws, c)) {
        return Some(When::Start);
    }
    if RECENT_CUES.iter().any(|c| has_cue(&ws, c)) {
        return Some(When::Latest);
    }
    None
}

/// Whether an instruction asks for a moment of the robot's own past ("where you were 5
/// minutes ago", "your initial spot", "the area you passed through lately"): the same
/// parser as the selector's temporal cues. No picture from elsewhere can show such a place.
pub fn refers_to_own_past(instruction: &str) -> bool {
    let probe = [MemoryChoice { caption: String::new(), timestamp_micros: 0 }];
    when(&canonical(instruction), &probe, 0).is_some()
}

/// Per-entry bonus for the time the instruction refers to.
fn temporal_bonus(lower: &str, entries: &[MemoryChoice], now: i64) -> Option<Vec<f32>> {
    let (min_t, max_t) = entries.iter().fold((i64::MAX, i64::MIN), |(a, b), e| {
        (a.min(e.timestamp_micros), b.max(e.timestamp_micros))
    });
    let span = ((max_t - min_t) as f32).max(1.0);
    let rel = |e: &MemoryChoice| (e.timestamp_micros - min_t) as f32 / span;
    Some(match when(lower, entries, now)? {
        When::Start => entries.iter().map(|e| 3.0 * (1.0 - rel(e)).powi(4)).collect(),
        When::Latest => entries.iter().map(|e| 3.0 * rel(e).powi(4)).collect(),
        When::At { t, tolerance } => entries
            .iter()
            .map(|e| 4.0 * (-((e.timestamp_micros as f64 - t).abs() / tolerance)).exp() as f32)
            .collect(),
    })
}

#[async_trait]
impl Vlm for BuiltinVlm {
    fn name(&self) -> &str {
        "builtin-vlm"
    }

    async fn caption(&self, frame: &VlmFrame) -> Result<String, ModelError> {
        let meta = frame.meta.as_ref().ok_or_else(|| ModelError::Unsupported {
            model: "the built-in VLM".into(),
            what: "caption this frame".into(),
            reason: "it captions simulator frames from their render metadata only; for robot \
                     images use an OpenAI-compatible server (--vlm openai:URL) or a local \
                     Qwen3-VL folder"
                .into(),
        })?;
        let key = format!(
            "{}|{}",
            meta.room,
            meta.objects.iter().map(|o| o.id.as_str()).collect::<Vec<_>>().join(",")
        );
        Ok(caption_from_meta(meta, hash(&key)))
    }

    async fn generate_instructions(
        &self,
        captions: &[String],
        n: usize,
    ) -> Result<Vec<VlmInstruction>, ModelError> {
        Ok(self.write_instructions(captions, n))
    }

    async fn select(
        &self,
        instruction: &str,
        entries: &[MemoryChoice],
        now_micros: i64,
    ) -> Result<Selection, ModelError> {
        self.choose(instruction, entries, now_micros)
            .ok_or_else(|| ModelError::Input("select from an empty memory".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj(cat: &str, colour: &str, x: f32, share: f32) -> VisibleObject {
        VisibleObject {
            id: format!("{cat}-1"),
            category: cat.into(),
            colour: colour.into(),
            size: "medium".into(),
            pixel_share: share,
            distance: 2.0,
            centre_x: x,
            room: "living room".into(),
            cell_share: Vec::new(),
        }
    }

    fn meta(objects: Vec<VisibleObject>) -> RenderMeta {
        RenderMeta {
            room: "living room".into(),
            room_kind: "living room".into(),
            objects,
            window_share: 0.2,
        }
    }

    #[test]
    fn captions_name_objects_positions_and_relations() {
        let m = meta(vec![obj("sofa", "red", 0.2, 0.3), obj("lamp", "yellow", 0.8, 0.05)]);
        let c = caption_from_meta(&m, 0);
        assert_eq!(
            c,
            "A living room with a large window; a red sofa on the left and a yellow lamp on the \
             right; the red sofa is to the left of the yellow lamp."
        );
        let variants: std::collections::BTreeSet<String> =
            (0..4).map(|v| caption_from_meta(&m, v)).collect();
        assert_eq!(variants.len(), 4);
        assert!(caption_from_meta(&meta(vec![]), 1).contains("corner of the living room"));
        let f = facts(&c);
        assert_eq!(f.rooms, vec!["living room"]);
        assert_eq!(f.objects, vec![("red".into(), "sofa"), ("yellow".into(), "lamp")]);
    }

    #[test]
    fn longest_category_wins() {
        let f = facts("A black office chair ahead and a brown chair on the left.");
        assert_eq!(f.objects, vec![("black".into(), "office chair"), ("brown".into(), "chair")]);
    }

    fn entries() -> Vec<MemoryChoice> {
        [
            "A kitchen with a white sink on the left and a grey fridge ahead.",
            "A living room with a red sofa ahead.",
            "An office with a brown desk on the right and a black monitor ahead.",
            "A bedroom with a blue bed ahead.",
        ]
        .iter()
        .enumerate()
        .map(|(i, c)| MemoryChoice {
            caption: c.to_string(),
            timestamp_micros: i as i64 * 120_000_000,
        })
        .collect()
    }

    #[test]
    fn selection_uses_objects_affordances_and_time() {
        let vlm = BuiltinVlm::new();
        let e = entries();
        let now = 8 * 60_000_000;
        let pick = |s: &str| vlm.choose(s, &e, now).unwrap();
        assert_eq!(pick("go to the red sofa").index, 1);
        assert_eq!(pick("I need to wash my hands").index, 0);
        assert_eq!(pick("I need to work on the computer").index, 2);
        assert_eq!(pick("the place seen at the start").index, 0);
        assert_eq!(pick("go back to the place you saw most recently").index, 3);
        // Entry 2 was seen at 4 min, i.e. 4 minutes before "now" (8 min).
        assert_eq!(pick("the place I was 4 minutes ago").index, 2);
        assert!(pick("go to the red sofa").confidence > 0.8);
        // Nothing in memory serves it: below the hybrid goal's 0.6, so the gallery is used.
        assert!(pick("I need to print a document").confidence < 0.6);
    }

    #[test]
    fn selection_understands_paraphrases_synonyms_and_times() {
        let vlm = BuiltinVlm::new();
        let e = entries();
        let now = 8 * 60_000_000;
        let pick = |s: &str| vlm.choose(s, &e, now).unwrap().index;
        assert_eq!(pick("Find the couch in the lounge"), 1);
        assert_eq!(pick("My fingers are sticky, where can I rinse them?"), 0);
        assert_eq!(pick("I am thirsty, is there any juice?"), 0);
        assert_eq!(pick("Where can I answer my email?"), 2);
        assert_eq!(pick("I am exhausted and would like to sleep"), 3);
        // Entries were seen at 0, 2, 4 and 6 min; now is 8 min.
        assert_eq!(pick("wherever you were 6 min earlier"), 1);
        assert_eq!(pick("the spot from two minutes before"), 3);
        assert_eq!(pick("where were you half an hour ago"), 0);
        assert_eq!(pick("the place seen 4 minutes into the run"), 2);
        assert_eq!(pick("where you began"), 0);
        assert_eq!(pick("the area you passed through lately"), 3);
        // Clock times against the entries' time of day (UTC): 00:04 is entry 2.
        assert_eq!(pick("the place you saw at 00:04"), 2);
    }

    #[test]
    fn selection_reads_what_is_ruled_out() {
        assert_eq!(
            split_negated("A lamp, but not the one in the office."),
            ("a lamp".to_string(), "not the one in the office".to_string())
        );
        assert_eq!(
            split_negated("Not the mirror this time, the shoe rack."),
            ("the shoe rack".to_string(), "not the mirror this time".to_string())
        );
        assert_eq!(
            split_negated("go to the red sofa"),
            ("go to the red sofa".into(), String::new())
        );
        let vlm = BuiltinVlm::new();
        let e = entries();
        let now = 8 * 60_000_000;
        let pick = |s: &str| vlm.choose(s, &e, now).unwrap().index;
        assert_eq!(pick("the sofa or the bed"), 1, "the first named wins a tie");
        assert_eq!(pick("the sofa or the bed, not the sofa"), 3);
        assert_eq!(pick("Forget the fridge; I am after the monitor."), 2);
        assert_eq!(pick("Somewhere to lie down, apart from the sofa."), 3);
        assert_eq!(pick("Somewhere to lie down, apart from the bed."), 1);
        // A room ruled out: of the two rooms that serve a nap, the one not named.
        assert_eq!(pick("I want to take a nap, but not in the bedroom."), 1);
    }

    #[test]
    fn among_entries_showing_the_object_the_one_where_it_is_the_subject_wins() {
        let vlm = BuiltinVlm::new();
        let e: Vec<MemoryChoice> = [
            "A kitchen; a white fridge on the left and a red sofa on the right in the distance.",
            "A living room; a red sofa on the left, a grey lamp ahead.",
            "View of the living room: a red sofa ahead close by and a grey lamp on the left.",
            "A bedroom; a blue bed ahead.",
        ]
        .iter()
        .map(|c| MemoryChoice { caption: c.to_string(), timestamp_micros: 0 })
        .collect();
        let sofa = vlm.choose("go to the red sofa", &e, 0).unwrap();
        assert_eq!(sofa.index, 2, "named first, ahead and close by");
        let of = |i: usize| {
            let f = facts(&e[i].caption);
            let rank = f.objects.iter().position(|(_, c)| *c == "sofa").unwrap();
            prominence(&e[i].caption, f.ends[rank], rank)
        };
        assert!(of(2) > of(1) && of(1) > of(0), "{} {} {}", of(2), of(1), of(0));
        // "office chair" is not a "chair": the chair's own words are read (second, to a
        // side, in the distance), not the office chair's (ahead, close by).
        let text = "an office chair ahead close by and a red chair on the left in the distance";
        let f = facts(text);
        let rank = f.objects.iter().position(|(_, c)| *c == "chair").unwrap();
        assert_eq!((rank, f.objects[0].1), (1, "office chair"));
        assert!((prominence(text, f.ends[rank], rank) - 0.2).abs() < 1e-6);
        // Prominence only orders entries with the same evidence, and leaves the scores (and
        // so the calibrated confidence) as they were.
        let scores = vlm.scores("go to the red sofa", &e, 0);
        assert_eq!(scores[0], scores[2], "{scores:?}");
        assert_eq!(sofa.confidence, vlm.calibration().select(&scores).unwrap().confidence);
        let lamp = vlm.choose("the grey lamp in the living room", &e, 0).unwrap();
        assert_eq!(lamp.index, 1, "named second but ahead: more prominent than on the left");
        // Categories that serve a need count as wanted too.
        let sinks: Vec<MemoryChoice> = [
            "A bathroom; a white mirror ahead and a white sink on the left in the distance.",
            "In the bathroom, a white sink ahead close by.",
        ]
        .iter()
        .map(|c| MemoryChoice { caption: c.to_string(), timestamp_micros: 0 })
        .collect();
        assert_eq!(vlm.choose("I need to wash my hands", &sinks, 0).unwrap().index, 1);
    }

    #[test]
    fn instructions_about_the_robots_own_past_are_told_apart() {
        for t in [
            "The spot from 8 mins previously.",
            "Return to where you were initially.",
            "The area you passed through lately.",
            "the place you saw at 00:04",
            "Where you began this trip.",
        ] {
            assert!(refers_to_own_past(t), "{t}");
        }
        for t in ["go to the red sofa", "I need to wash my hands", "the room with a large window"] {
            assert!(!refers_to_own_past(t), "{t}");
        }
    }

    #[test]
    fn calibration_is_monotone_in_evidence() {
        let c = SelectorCalibration::default();
        let strong = c.select(&[6.0, 0.0, 0.0, 0.0]).unwrap();
        let weak = c.select(&[2.0, 0.0, 0.0, 0.0]).unwrap();
        let none = c.select(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(strong.index, 0);
        assert!(strong.confidence > weak.confidence && weak.confidence > none.confidence);
        // No evidence at all: below the hybrid goal's 0.6 (the fit puts it near the chance
        // that an arbitrary entry is right on the training scenes).
        assert!(none.confidence < 0.6, "no evidence at all: {}", none.confidence);
        assert!(c.select(&[]).is_none());
    }

    #[test]
    fn instructions_cover_every_category() {
        let caps: Vec<String> = entries().into_iter().map(|e| e.caption).collect();
        let v = BuiltinVlm::new().write_instructions(&caps, 50);
        for cat in InstructionCategory::ALL {
            assert!(v.iter().any(|i| i.category == cat), "no {cat:?} in {v:?}");
        }
        assert!(v.iter().any(|i| i.text == "I need to wash my hands"));
        let unique: std::collections::BTreeSet<&str> = v.iter().map(|i| i.text.as_str()).collect();
        assert_eq!(unique.len(), v.len());
        assert_eq!(v, BuiltinVlm::new().write_instructions(&caps, 50));
    }
}
