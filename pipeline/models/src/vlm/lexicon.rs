//! What the built-in VLM knows about words, as an instruction-following model knows it from
//! its pre-training: other names for the simulator's object categories and rooms, the needs
//! and activities people voice and the things that serve them, and how people say when.
//!
//! Written as general knowledge of each need (its verbs, nouns and symptoms), not from any
//! instruction set: the held-out evaluation sets (jobs crate, `heldout`) use their own
//! templates and vocabulary, and the retrieval evaluation measures how well this transfers.

/// Other words for a category, mapped onto the simulator's name (whole words only).
pub(crate) const CATEGORY_SYNONYMS: &[(&str, &str)] = &[
    ("couch", "sofa"),
    ("settee", "sofa"),
    ("television", "tv"),
    ("telly", "tv"),
    ("tv set", "tv"),
    ("grand piano", "piano"),
    ("keyboard instrument", "piano"),
    ("bedside table", "nightstand"),
    ("night table", "nightstand"),
    ("closet", "wardrobe"),
    ("chest of drawers", "dresser"),
    ("writing desk", "desk"),
    ("computer screen", "monitor"),
    ("screen", "monitor"),
    ("swivel chair", "office chair"),
    ("desk chair", "office chair"),
    ("file cabinet", "filing cabinet"),
    ("refrigerator", "fridge"),
    ("freezer", "fridge"),
    ("stove", "oven"),
    ("cooker", "oven"),
    ("dish washer", "dishwasher"),
    ("breakfast bar", "kitchen island"),
    ("dinner table", "dining table"),
    ("loo", "toilet"),
    ("wc", "toilet"),
    ("washbasin", "sink"),
    ("basin", "sink"),
    ("bath tub", "bathtub"),
    ("tub", "bathtub"),
    ("shoe shelf", "shoe rack"),
    ("coat hanger", "coat rack"),
    ("coat stand", "coat rack"),
    ("looking glass", "mirror"),
    ("bookcase", "bookshelf"),
    ("book shelf", "bookshelf"),
    ("easy chair", "armchair"),
    ("recliner", "armchair"),
    ("houseplant", "plant"),
    ("potted plant", "plant"),
    ("floor lamp", "lamp"),
    ("carpet", "rug"),
    ("mat", "rug"),
    ("stool", "chair"),
    ("rubbish bin", "trash can"),
    ("waste bin", "trash can"),
    ("garbage can", "trash can"),
    ("bin", "trash can"),
    ("washer", "washing machine"),
    ("hamper", "laundry basket"),
    ("cupboard", "cabinet"),
];

/// Other names for room kinds.
pub(crate) const ROOM_SYNONYMS: &[(&str, &str)] = &[
    ("lounge", "living room"),
    ("sitting room", "living room"),
    ("family room", "living room"),
    ("den", "living room"),
    ("washroom", "bathroom"),
    ("restroom", "bathroom"),
    ("bedchamber", "bedroom"),
    ("sleeping room", "bedroom"),
    ("study", "office"),
    ("workroom", "office"),
    ("corridor", "hallway"),
    ("hall", "hallway"),
    ("entrance", "hallway"),
    ("entryway", "hallway"),
    ("foyer", "hallway"),
    ("utility room", "laundry room"),
    ("dining area", "dining room"),
];

/// Other spellings of colours.
pub(crate) const COLOUR_SYNONYMS: &[(&str, &str)] =
    &[("gray", "grey"), ("violet", "purple"), ("crimson", "red"), ("navy", "blue")];

/// A need or activity: the cues that voice it (whole words, or phrases; a cue matches a
/// word's stem, so "washing" matches "wash") and the categories that serve it, best first.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Need {
    pub name: &'static str,
    pub cues: &'static [&'static str],
    pub serves: &'static [&'static str],
}

const fn need(
    name: &'static str,
    cues: &'static [&'static str],
    serves: &'static [&'static str],
) -> Need {
    Need { name, cues, serves }
}

/// Needs (functional instructions) and activities (compositional ones).
pub(crate) const NEEDS: &[Need] = &[
    need(
        "wash",
        &["wash", "rinse", "scrub", "soap", "hand", "finger", "sticky", "greasy", "teeth"],
        &["sink", "bathtub"],
    ),
    need(
        "sleep",
        &["nap", "sleep", "tired", "exhaust", "doze", "snooze", "bedtime", "lie down", "drowsy"],
        &["bed", "sofa"],
    ),
    need("print", &["print", "printout", "hard copy", "photocopy"], &["printer"]),
    need(
        "cold",
        &[
            "cold", "chill", "thirsty", "thirst", "drink", "milk", "juice", "ice", "leftover",
            "grocer", "soda",
        ],
        &["fridge"],
    ),
    need(
        "watch",
        &["watch", "news", "film", "movie", "cartoon", "episode", "channel", "series", "footy"],
        &["tv", "sofa"],
    ),
    need(
        "laundry",
        &["laundry", "dirty clothes", "sock", "towel", "detergent", "spin cycle"],
        &["washing machine", "laundry basket"],
    ),
    need(
        "cook",
        &["bake", "cake", "roast", "cook", "pizza", "bread", "casserole", "heat up", "warm up"],
        &["oven", "kitchen island"],
    ),
    need(
        "read",
        &["read", "book", "novel", "story", "magazine", "poem", "literature"],
        &["bookshelf", "armchair", "lamp"],
    ),
    need(
        "charge",
        &["charge", "charger", "battery", "plug", "socket", "phone", "laptop", "tablet"],
        &["desk", "nightstand"],
    ),
    need("toilet", &["pee", "relieve", "nature call", "bathroom break", "potty"], &["toilet"]),
    need("bathe", &["bath", "soak", "bubble", "bathe"], &["bathtub"]),
    need(
        "plants",
        &["plant", "flower", "greenery", "leaves", "garden", "water the", "soil"],
        &["plant"],
    ),
    need(
        "music",
        &["music", "tune", "melody", "song", "chord", "scales", "practis", "practic", "compose"],
        &["piano"],
    ),
    need(
        "rubbish",
        &["throw", "rubbish", "trash", "garbage", "litter", "wrapper", "dispose", "junk", "peel"],
        &["trash can"],
    ),
    need(
        "look",
        &["hair", "reflection", "makeup", "make-up", "appearance", "outfit", "look at myself"],
        &["mirror"],
    ),
    need("shoes", &["shoe", "boot", "sneaker", "trainer", "footwear", "slipper"], &["shoe rack"]),
    need("coat", &["coat", "jacket", "hang up", "scarf", "raincoat", "hat"], &["coat rack"]),
    need(
        "files",
        &["file", "paper", "paperwork", "document", "record", "folder", "invoice", "receipt"],
        &["filing cabinet", "printer"],
    ),
    need(
        "dishes",
        &["dish", "plate", "cutlery", "mug", "saucepan", "pan", "crockery", "glasses"],
        &["dishwasher", "sink"],
    ),
    need(
        "eat",
        &["eat", "meal", "dinner", "lunch", "breakfast", "dine", "hungry", "supper", "feast"],
        &["dining table", "kitchen island", "chair"],
    ),
    need(
        "work",
        &["work", "computer", "email", "typing", "spreadsheet", "code", "homework", "office work"],
        &["desk", "monitor", "office chair"],
    ),
    need(
        "clothes",
        &["clothes", "clothing", "shirt", "trouser", "sweater", "jumper", "garment", "dress"],
        &["wardrobe", "dresser"],
    ),
    need(
        "sit",
        &["sit", "seat", "off my feet", "load off", "my legs", "perch"],
        &["sofa", "armchair", "bench", "chair"],
    ),
    need("light", &["light", "dark", "dim", "brighter", "illuminat", "see better"], &["lamp"]),
    need(
        "store",
        &["store", "storage", "put away", "stash", "tidy away", "keep my"],
        &["cabinet", "dresser"],
    ),
    need(
        "relax",
        &["relax", "comfort", "cosy", "cozy", "unwind", "chill out", "lounge about", "rest"],
        &["sofa", "armchair", "rug"],
    ),
    need("freshen", &["freshen", "clean up", "my face", "shave"], &["sink", "mirror", "bathtub"]),
    need(
        "dress",
        &["get ready", "morning", "get dressed", "change clothes", "dressed"],
        &["wardrobe", "mirror", "dresser"],
    ),
    need(
        "quiet",
        &["quiet", "peace", "calm", "silent", "alone"],
        &["bookshelf", "armchair", "lamp"],
    ),
];

/// Words for "at the start" and "most recently".
pub(crate) const START_CUES: &[&str] = &[
    "at the start",
    "first",
    "beginning",
    "began",
    "begin",
    "earliest",
    "initially",
    "outset",
    "originally",
    "when you arrived",
    "starting point",
];
pub(crate) const RECENT_CUES: &[&str] = &[
    "most recent",
    "recently",
    "last",
    "latest",
    "lately",
    "just now",
    "a moment ago",
    "newest",
    "just saw",
    "just passed",
];

/// Number words, for "five minutes ago".
pub(crate) const NUMBER_WORDS: &[(&str, f64)] = &[
    ("a", 1.0),
    ("an", 1.0),
    ("one", 1.0),
    ("two", 2.0),
    ("three", 3.0),
    ("four", 4.0),
    ("five", 5.0),
    ("six", 6.0),
    ("seven", 7.0),
    ("eight", 8.0),
    ("nine", 9.0),
    ("ten", 10.0),
    ("eleven", 11.0),
    ("twelve", 12.0),
    ("fifteen", 15.0),
    ("twenty", 20.0),
    ("thirty", 30.0),
    ("forty", 40.0),
    ("fifty", 50.0),
    ("sixty", 60.0),
    ("few", 3.0),
    ("couple", 2.0),
    ("several", 5.0),
];

/// A crude stemmer for cue matching: plural and verb endings off.
pub(crate) fn stem(word: &str) -> &str {
    for suffix in ["ing", "ed", "es", "s"] {
        if word.len() > suffix.len() + 3
            && let Some(s) = word.strip_suffix(suffix)
        {
            return s;
        }
    }
    word
}

/// Lower-case words of a text, punctuation removed (hyphens kept inside words).
pub(crate) fn words(text: &str) -> Vec<String> {
    text.to_ascii_lowercase()
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '-' || c == ':' || c == '\''))
        .map(|w| w.trim_matches(|c| c == '-' || c == '\'' || c == ':').to_string())
        .filter(|w| !w.is_empty())
        .collect()
}

/// What may follow a one-word cue ("illuminat" + "ion"); not "y", or "read" would match "ready".
const ENDINGS: &[&str] =
    &["", "s", "es", "ies", "ing", "ed", "er", "ers", "ion", "ions", "e", "able", "ate"];

/// Whether `cue` occurs in `ws`: a one-word cue against each word's stem (or as a prefix of
/// it, for cues that are stems themselves), a phrase as consecutive words.
pub(crate) fn has_cue(ws: &[String], cue: &str) -> bool {
    let parts: Vec<&str> = cue.split(' ').collect();
    if parts.len() == 1 {
        return ws.iter().any(|w| {
            stem(w) == cue || w.strip_prefix(cue).is_some_and(|rest| ENDINGS.contains(&rest))
        });
    }
    ws.windows(parts.len()).any(|win| win.iter().zip(&parts).all(|(w, p)| w == p || stem(w) == *p))
}

/// The text with synonyms replaced by the simulator's names (whole words, longest first).
pub(crate) fn canonical(text: &str) -> String {
    let mut out = format!(" {} ", words(text).join(" "));
    let mut all: Vec<(&str, &str)> =
        CATEGORY_SYNONYMS.iter().chain(ROOM_SYNONYMS).chain(COLOUR_SYNONYMS).copied().collect();
    all.sort_by_key(|(from, _)| std::cmp::Reverse(from.len()));
    for (from, to) in all {
        for form in [format!(" {from} "), format!(" {from}s ")] {
            // Padding spaces make the match whole-word; `to` keeps them.
            out = out.replace(&form, &format!(" {to} "));
        }
    }
    out.trim().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synonyms_and_cues() {
        assert_eq!(canonical("Find the couch in the lounge!"), "find the sofa in the living room");
        assert_eq!(canonical("the Gray refrigerators"), "the grey fridge");
        let ws = words("I'm washing my hands");
        assert!(has_cue(&ws, "wash") && has_cue(&ws, "hand"));
        assert!(has_cue(&words("Time to lie down"), "lie down"));
        assert!(!has_cue(&words("the dishwasher"), "wash"));
    }
}
