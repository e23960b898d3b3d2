//! Prompts and strict reply parsing shared by the VLMs that read text (the OpenAI-compatible
//! client and the local Qwen3-VL).

use serde::Deserialize;

use super::{InstructionCategory, MemoryChoice, VlmInstruction};
use crate::ModelError;

pub const CAPTION_SYSTEM: &str = "You describe what a mobile robot's camera sees, for its \
    navigation memory. Answer with one sentence: the kind of room, the salient objects with \
    their colour and size, and where they are in the view (left, ahead, right; near or far).";

pub const CAPTION_USER: &str = "Describe this view.";

pub const INSTRUCTIONS_SYSTEM: &str = "You write navigation instructions for a home robot.";

pub const SELECT_SYSTEM: &str =
    "You match a robot's navigation instruction to one of its memories.";

/// Selection needs something to select from.
pub fn require_entries(entries: &[MemoryChoice]) -> Result<(), ModelError> {
    if entries.is_empty() {
        Err(ModelError::Input("select from an empty memory".into()))
    } else {
        Ok(())
    }
}

pub fn instructions_prompt(captions: &[String], n: usize) -> String {
    let mut s =
        String::from("These are captions of places a robot has seen, one per memory entry:\n");
    for (i, c) in captions.iter().enumerate() {
        s.push_str(&format!("{i}. {c}\n"));
    }
    s.push_str(&format!(
        "\nWrite {n} different navigation instructions a person could give this robot, each \
         answerable by one of the places above, spread evenly over five categories: object \
         (\"go to the red sofa\"), functional (\"I need to wash my hands\"), spatial (\"the \
         room with the large window\"), compositional (\"a quiet place to read\") and temporal \
         (\"the place seen at the start\").\nAnswer with JSON only, exactly of this form: \
         {{\"instructions\": [{{\"category\": \"object\", \"text\": \"...\"}}]}}"
    ));
    s
}

/// "12 min ago" and the like, for the selector's prompt.
pub fn ago(now_micros: i64, t_micros: i64) -> String {
    let s = ((now_micros - t_micros) as f64 / 1e6).max(0.0);
    if s < 90.0 {
        format!("{s:.0} s ago")
    } else if s < 5400.0 {
        format!("{:.0} min ago", s / 60.0)
    } else {
        format!("{:.1} h ago", s / 3600.0)
    }
}

pub fn select_prompt(instruction: &str, entries: &[MemoryChoice], now_micros: i64) -> String {
    let mut s = String::from("Memory entries of places the robot has seen, with when:\n");
    for (i, e) in entries.iter().enumerate() {
        s.push_str(&format!("{i}. ({}) {}\n", ago(now_micros, e.timestamp_micros), e.caption));
    }
    s.push_str(&format!(
        "\nInstruction: \"{instruction}\"\nWhich entry is the place the instruction asks for? \
         If several show it, choose the one where it is closest and most central. \
         Answer with JSON only, exactly of this form: {{\"index\": N}}"
    ));
    s
}

/// The JSON object in a reply: the whole text, or the inside of one ```json fence.
fn json_body(reply: &str) -> &str {
    let t = reply.trim();
    if let Some(rest) = t.strip_prefix("```") {
        let rest = rest.strip_prefix("json").unwrap_or(rest);
        if let Some(end) = rest.rfind("```") {
            return rest[..end].trim();
        }
    }
    t
}

fn bad(reason: impl Into<String>, reply: &str) -> ModelError {
    let mut r = reply.to_string();
    if r.len() > 400 {
        let mut cut = 400;
        while !r.is_char_boundary(cut) {
            cut -= 1;
        }
        r.truncate(cut);
        r.push_str("...");
    }
    ModelError::BadReply { reason: reason.into(), reply: r }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InstructionsReply {
    instructions: Vec<InstructionItem>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InstructionItem {
    category: String,
    text: String,
}

/// Parses `{"instructions": [{"category", "text"}]}`; every item must have a known category
/// and a non-empty text. At most `n` are kept.
pub fn parse_instructions(reply: &str, n: usize) -> Result<Vec<VlmInstruction>, ModelError> {
    let parsed: InstructionsReply = serde_json::from_str(json_body(reply))
        .map_err(|e| bad(format!("not the instructions JSON ({e})"), reply))?;
    let mut out = Vec::new();
    for item in parsed.instructions {
        let category = InstructionCategory::parse(&item.category).ok_or_else(|| {
            bad(format!("unknown instruction category `{}`", item.category), reply)
        })?;
        let text = item.text.trim();
        if text.is_empty() {
            return Err(bad("an instruction with empty text", reply));
        }
        out.push(VlmInstruction { category, text: text.to_string() });
    }
    if out.is_empty() {
        return Err(bad("no instructions", reply));
    }
    out.truncate(n);
    Ok(out)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SelectReply {
    index: usize,
}

/// Parses `{"index": N}` with N < `len`; also returns the byte span of N's digits in the
/// reply, which the logprob confidence needs.
pub fn parse_select(
    reply: &str,
    len: usize,
) -> Result<(usize, std::ops::Range<usize>), ModelError> {
    let body = json_body(reply);
    let parsed: SelectReply = serde_json::from_str(body)
        .map_err(|e| bad(format!("not the selection JSON ({e})"), reply))?;
    if parsed.index >= len {
        return Err(bad(format!("index {} out of range (0..{len})", parsed.index), reply));
    }
    let digits = parsed.index.to_string();
    let key = reply.find("\"index\"").ok_or_else(|| bad("no \"index\" key", reply))?;
    let start = reply[key..]
        .find(digits.as_str())
        .map(|o| key + o)
        .ok_or_else(|| bad("index digits not found", reply))?;
    Ok((parsed.index, start..start + digits.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strict_parsing() {
        let r = r#"{"instructions": [{"category": "object", "text": "go to the sofa"}, {"category": "temporal", "text": "where I started"}]}"#;
        let v = parse_instructions(r, 5).unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v[1].category, InstructionCategory::Temporal);
        let fenced = format!("```json\n{r}\n```");
        assert_eq!(parse_instructions(&fenced, 1).unwrap().len(), 1);
        assert!(
            parse_instructions(r#"{"instructions": [{"category": "poetic", "text": "x"}]}"#, 5)
                .is_err()
        );
        assert!(parse_instructions(r#"{"instructions": []}"#, 5).is_err());
        assert!(parse_instructions("Sure! Here are some instructions", 5).is_err());
        let (i, span) = parse_select(r#"{"index": 12}"#, 20).unwrap();
        assert_eq!(i, 12);
        assert_eq!(&r#"{"index": 12}"#[span], "12");
        assert!(parse_select(r#"{"index": 3}"#, 3).is_err());
        assert!(parse_select(r#"{"idx": 1}"#, 3).is_err());
    }
}
