//! A VLM behind an OpenAI-compatible chat completions API (vLLM, Ollama and llama.cpp serve
//! it; the paper's model is Qwen3-VL-8B-Instruct). Images go as base64 data URIs; replies
//! are parsed strictly; the selector's confidence is the probability of the chosen index's
//! tokens, from the reply's logprobs.

use std::time::Duration;

use async_trait::async_trait;
use base64::Engine;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::prompts;
use super::{MemoryChoice, Selection, Vlm, VlmFrame, VlmInstruction};
use crate::ModelError;

/// How to reach the server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OpenAiVlmConfig {
    /// Up to and including `/v1`, e.g. `http://127.0.0.1:8000/v1`.
    pub base_url: String,
    /// The served model name, e.g. `Qwen/Qwen3-VL-8B-Instruct`.
    pub model: String,
    /// Sent as a bearer token when set (read from `OPENAI_API_KEY` by the CLI).
    #[serde(skip_serializing)]
    pub api_key: Option<String>,
    /// Per request.
    pub timeout_s: f64,
    /// Extra attempts after a failed request or a malformed reply.
    pub retries: u32,
    /// Caption length limit.
    pub max_caption_tokens: u32,
}

impl Default for OpenAiVlmConfig {
    fn default() -> Self {
        Self {
            base_url: "http://127.0.0.1:8000/v1".into(),
            model: "Qwen/Qwen3-VL-8B-Instruct".into(),
            api_key: None,
            timeout_s: 60.0,
            retries: 2,
            max_caption_tokens: 96,
        }
    }
}

/// The client.
#[derive(Debug, Clone)]
pub struct OpenAiVlm {
    cfg: OpenAiVlmConfig,
    http: reqwest::Client,
    name: String,
}

/// What we read from a chat completion.
#[derive(Debug, Deserialize)]
struct Completion {
    choices: Vec<Choice>,
}

#[derive(Debug, Deserialize)]
struct Choice {
    message: Message,
    #[serde(default)]
    logprobs: Option<Logprobs>,
}

#[derive(Debug, Deserialize)]
struct Message {
    #[serde(default)]
    content: Option<String>,
}

#[derive(Debug, Deserialize)]
struct Logprobs {
    #[serde(default)]
    content: Option<Vec<TokenLogprob>>,
}

#[derive(Debug, Deserialize)]
struct TokenLogprob {
    token: String,
    logprob: f64,
}

impl OpenAiVlm {
    pub fn new(cfg: OpenAiVlmConfig) -> Result<Self, ModelError> {
        if !(cfg.base_url.starts_with("http://") || cfg.base_url.starts_with("https://")) {
            return Err(ModelError::Input(format!(
                "VLM base URL `{}` must start with http:// or https:// (e.g. \
                 http://127.0.0.1:8000/v1)",
                cfg.base_url
            )));
        }
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs_f64(cfg.timeout_s.max(0.1)))
            .build()
            .map_err(|e| ModelError::Server { url: cfg.base_url.clone(), reason: e.to_string() })?;
        let name = format!("openai:{}", cfg.model);
        Ok(Self { cfg, http, name })
    }

    fn url(&self) -> String {
        format!("{}/chat/completions", self.cfg.base_url.trim_end_matches('/'))
    }

    /// One POST with retries on transport errors and 5xx; 4xx is not retried.
    async fn post(&self, body: &Value) -> Result<Completion, ModelError> {
        let url = self.url();
        let mut last = String::new();
        for attempt in 0..=self.cfg.retries {
            if attempt > 0 {
                // Back off a little; tokio's timer, not a blocking sleep.
                tokio::time::sleep(Duration::from_millis(200 * (1 << attempt.min(5)))).await;
            }
            let mut req = self.http.post(&url).json(body);
            if let Some(key) = &self.cfg.api_key {
                req = req.bearer_auth(key);
            }
            let resp = match req.send().await {
                Ok(r) => r,
                Err(e) => {
                    last = if e.is_timeout() {
                        format!("timed out after {} s", self.cfg.timeout_s)
                    } else {
                        format!("request failed: {e}")
                    };
                    tracing::warn!(%url, attempt, "VLM request failed: {last}");
                    continue;
                }
            };
            let status = resp.status();
            let text = resp.text().await.unwrap_or_default();
            if status.is_server_error() {
                last = format!("HTTP {status}: {}", text.chars().take(300).collect::<String>());
                tracing::warn!(%url, attempt, "VLM server error: {last}");
                continue;
            }
            if !status.is_success() {
                return Err(ModelError::Server {
                    url,
                    reason: format!(
                        "HTTP {status}: {}",
                        text.chars().take(300).collect::<String>()
                    ),
                });
            }
            return serde_json::from_str(&text).map_err(|e| ModelError::BadReply {
                reason: format!("not a chat completion ({e})"),
                reply: text.chars().take(400).collect(),
            });
        }
        Err(ModelError::Server {
            url,
            reason: format!("gave up after {} attempts: {last}", self.cfg.retries + 1),
        })
    }

    fn content(c: &Completion) -> Result<&str, ModelError> {
        c.choices.first().and_then(|ch| ch.message.content.as_deref()).ok_or_else(|| {
            ModelError::BadReply { reason: "no message content".into(), reply: String::new() }
        })
    }

    /// Runs `parse` on the reply; a malformed reply is retried like a failed request.
    async fn ask<T>(
        &self,
        body: Value,
        parse: impl Fn(&Completion) -> Result<T, ModelError>,
    ) -> Result<T, ModelError> {
        let mut err = None;
        for attempt in 0..=self.cfg.retries {
            let completion = self.post(&body).await?;
            match parse(&completion) {
                Ok(v) => return Ok(v),
                Err(e) => {
                    tracing::warn!(attempt, "malformed VLM reply: {e}");
                    err = Some(e);
                }
            }
        }
        Err(err.unwrap_or_else(|| ModelError::BadReply {
            reason: "no reply".into(),
            reply: String::new(),
        }))
    }

    fn text_message(system: &str, user: &str) -> Value {
        json!([{"role": "system", "content": system}, {"role": "user", "content": user}])
    }
}

/// `data:image/...;base64,...` for JPEG or PNG bytes.
pub fn data_uri(image: &[u8]) -> Result<String, ModelError> {
    let mime = if image.starts_with(&[0xFF, 0xD8]) {
        "image/jpeg"
    } else if image.starts_with(b"\x89PNG") {
        "image/png"
    } else {
        return Err(ModelError::Input("the frame is neither JPEG nor PNG".into()));
    };
    Ok(format!("data:{mime};base64,{}", base64::engine::general_purpose::STANDARD.encode(image)))
}

/// The probability of the tokens that spell the chosen index: exp of the sum of their
/// logprobs, the tokens found by their character span in the reply.
fn span_confidence(tokens: &[TokenLogprob], span: std::ops::Range<usize>) -> Option<f32> {
    let mut at = 0usize;
    let mut sum = 0.0f64;
    let mut hit = false;
    for t in tokens {
        let end = at + t.token.len();
        if end > span.start && at < span.end {
            sum += t.logprob;
            hit = true;
        }
        at = end;
    }
    hit.then(|| sum.exp().clamp(0.0, 1.0) as f32)
}

#[async_trait]
impl Vlm for OpenAiVlm {
    fn name(&self) -> &str {
        &self.name
    }

    async fn caption(&self, frame: &VlmFrame) -> Result<String, ModelError> {
        let uri = data_uri(&frame.image)?;
        let body = json!({
            "model": self.cfg.model,
            "temperature": 0.0,
            "max_tokens": self.cfg.max_caption_tokens,
            "messages": [
                {"role": "system", "content": prompts::CAPTION_SYSTEM},
                {"role": "user", "content": [
                    {"type": "image_url", "image_url": {"url": uri}},
                    {"type": "text", "text": prompts::CAPTION_USER},
                ]},
            ],
        });
        self.ask(body, |c| {
            let text = Self::content(c)?.trim();
            if text.is_empty() {
                return Err(ModelError::BadReply {
                    reason: "empty caption".into(),
                    reply: String::new(),
                });
            }
            Ok(text.to_string())
        })
        .await
    }

    async fn generate_instructions(
        &self,
        captions: &[String],
        n: usize,
    ) -> Result<Vec<VlmInstruction>, ModelError> {
        let body = json!({
            "model": self.cfg.model,
            "temperature": 0.7,
            "response_format": {"type": "json_object"},
            "messages": Self::text_message(
                prompts::INSTRUCTIONS_SYSTEM,
                &prompts::instructions_prompt(captions, n),
            ),
        });
        self.ask(body, |c| prompts::parse_instructions(Self::content(c)?, n)).await
    }

    async fn select(
        &self,
        instruction: &str,
        entries: &[MemoryChoice],
        now_micros: i64,
    ) -> Result<Selection, ModelError> {
        prompts::require_entries(entries)?;
        let body = json!({
            "model": self.cfg.model,
            "temperature": 0.0,
            "logprobs": true,
            "top_logprobs": 1,
            "response_format": {"type": "json_object"},
            "messages": Self::text_message(
                prompts::SELECT_SYSTEM,
                &prompts::select_prompt(instruction, entries, now_micros),
            ),
        });
        let url = self.url();
        self.ask(body, |c| {
            let content = Self::content(c)?;
            let (index, span) = prompts::parse_select(content, entries.len())?;
            let tokens = c
                .choices
                .first()
                .and_then(|ch| ch.logprobs.as_ref())
                .and_then(|l| l.content.as_deref())
                .ok_or_else(|| ModelError::Server {
                    url: url.clone(),
                    reason: "the reply has no logprobs, which the confidence needs; use a \
                             server that returns them (vLLM, llama.cpp server, Ollama >= 0.12)"
                        .into(),
                })?;
            let confidence = span_confidence(tokens, span).ok_or_else(|| ModelError::BadReply {
                reason: "the logprob tokens do not spell the reply".into(),
                reply: content.to_string(),
            })?;
            Ok(Selection { index, confidence })
        })
        .await
    }
}
