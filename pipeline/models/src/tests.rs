//! Tests of the model loaders on tiny random checkpoints, of the real MiniLM when present,
//! and of the OpenAI-compatible client against a local server speaking the protocol.

use std::sync::{Arc, Mutex};

use candle_core::Device;
use image::RgbImage;

use crate::*;

fn image(seed: u8) -> RgbImage {
    RgbImage::from_fn(64, 48, |x, y| {
        image::Rgb([(x as u8).wrapping_mul(seed), (y as u8).wrapping_mul(3), seed.wrapping_mul(40)])
    })
}

fn assert_unit(v: &[Vec<f32>], dim: usize) {
    for row in v {
        assert_eq!(row.len(), dim);
        let n: f32 = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "norm {n}");
    }
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
}

/// The contract every embedder keeps: unit vectors of `dim`, batch-invariant, deterministic,
/// different inputs give different vectors.
fn check_embedder(e: &dyn ImageTextEmbedder, dim: usize) {
    assert_eq!(e.dim(), dim);
    let (a, b) = (image(1), image(7));
    let both = e.embed_images(&[&a, &b]).unwrap();
    assert_unit(&both, dim);
    let alone = e.embed_images(&[&b]).unwrap();
    assert!(close(&both[1], &alone[0], 1e-4), "image batch changes the result");
    assert!(!close(&both[0], &both[1], 1e-3), "different images, same vector");
    let texts = e.embed_texts(&["a red sofa", "go to the kitchen and the blue bed"]).unwrap();
    assert_unit(&texts, dim);
    let one = e.embed_texts(&["a red sofa"]).unwrap();
    assert!(close(&texts[0], &one[0], 1e-4), "padding changes the text embedding");
    assert!(!close(&texts[0], &texts[1], 1e-3));
    assert_eq!(e.embed_texts(&["a red sofa"]).unwrap(), one);
}

#[test]
fn tiny_clip_and_siglip_load_through_the_real_loaders() {
    let dir = tempfile::tempdir().unwrap();
    let clip_dir = dir.path().join("clip");
    tiny::write_tiny_clip(&clip_dir, 1).unwrap();
    let clip = HfClipEmbedder::load(&clip_dir, &Device::Cpu).unwrap();
    check_embedder(&clip, 24);
    let siglip_dir = dir.path().join("siglip");
    tiny::write_tiny_siglip(&siglip_dir, 2).unwrap();
    let siglip = HfSiglipEmbedder::load(&siglip_dir, &Device::Cpu).unwrap();
    check_embedder(&siglip, 32);
    // Same seed, same checkpoint bytes.
    let again = dir.path().join("clip2");
    tiny::write_tiny_clip(&again, 1).unwrap();
    let a = std::fs::read(clip_dir.join("model.safetensors")).unwrap();
    let b = std::fs::read(again.join("model.safetensors")).unwrap();
    assert_eq!(a, b);
}

#[test]
fn tiny_bert_pools_like_sentence_transformers() {
    let dir = tempfile::tempdir().unwrap();
    tiny::write_tiny_bert(dir.path(), 3).unwrap();
    let m = MiniLm::load(dir.path(), &Device::Cpu).unwrap();
    let both = m.encode(&["a red sofa", "the blue bed in the bedroom on the left"]).unwrap();
    let one = m.encode(&["a red sofa"]).unwrap();
    let both: Vec<Vec<f32>> = both.to_vec2().unwrap();
    let one: Vec<Vec<f32>> = one.to_vec2().unwrap();
    assert_unit(&both, 32);
    assert!(close(&both[0], &one[0], 1e-5), "padding leaks into the mean pooling");
}

#[test]
fn missing_model_folders_say_how_to_get_them() {
    let dir = tempfile::tempdir().unwrap();
    let err = MiniLm::load(&dir.path().join("nope"), &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("nope") && err.contains("scripts/setup.sh"), "{err}");
    std::fs::write(dir.path().join("config.json"), "{}").unwrap();
    let err = MiniLm::load(dir.path(), &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("config.json does not parse"), "{err}");
    let err = SceneClipEmbedder::load_with(
        &dir.path().join("absent"),
        {
            let bert = dir.path().join("bert");
            tiny::write_tiny_bert(&bert, 1).unwrap();
            MiniLm::load(&bert, &Device::Cpu).unwrap()
        },
        &Device::Cpu,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("alldaynav train embedder"), "{err}");
}

#[test]
fn scene_clip_round_trips_through_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let bert = dir.path().join("bert");
    tiny::write_tiny_bert(&bert, 4).unwrap();
    let cfg = SceneClipConfig { text_dim: 32, embed_dim: 16, ..Default::default() };
    let clip_dir = dir.path().join("scene-clip");
    tiny::write_checkpoint(
        &clip_dir,
        &serde_json::to_value(&cfg).unwrap(),
        &tiny::word_tokenizer(&[], &[], None).unwrap(),
        5,
        |vb| SceneClip::new(&cfg, vb),
    )
    .unwrap();
    let e = SceneClipEmbedder::load_with(
        &clip_dir,
        MiniLm::load(&bert, &Device::Cpu).unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    check_embedder(&e, 16);
    // A 128 x 96 render and a 64 x 48 one both work (resized).
    let big = RgbImage::from_pixel(128, 96, image::Rgb([10, 200, 30]));
    assert_unit(&e.embed_images(&[&big]).unwrap(), 16);
}

#[test]
fn real_minilm_knows_what_words_mean() {
    let dir = MiniLm::default_dir();
    if !dir.join("model.safetensors").is_file() {
        let required =
            std::env::var_os("CI").is_some() || std::env::var_os("ALLDAYNAV_REQUIRE_ALL").is_some();
        assert!(!required, "all-MiniLM-L6-v2 is not at {} (run scripts/setup.sh)", dir.display());
        return;
    }
    let m = MiniLm::load(&dir, &Device::Cpu).unwrap();
    let v: Vec<Vec<f32>> = m
        .encode(&[
            "go to the red sofa",
            "a red couch in the living room",
            "a white toilet in the bathroom",
        ])
        .unwrap()
        .to_vec2()
        .unwrap();
    assert_unit(&v, MINILM_DIM);
    let near = cosine(&v[0], &v[1]);
    let far = cosine(&v[0], &v[2]);
    assert!(near > far + 0.2, "sofa~couch {near}, sofa~toilet {far}");

    // Against an independent numpy implementation of the same model (tokeniser, encoder,
    // pooling), batched with padding on our side and one at a time on its side.
    let sentences =
        ["A red sofa on the left, close by.", "go to the kitchen", "I need to wash my hands"];
    let ours: Vec<Vec<f32>> = m.encode(&sentences).unwrap().to_vec2().unwrap();
    let script = crate::repo_root().join("scripts/check_minilm.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(&dir)
        .args(sentences)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reference: Vec<Vec<f32>> = serde_json::from_slice(&out.stdout).unwrap();
    for (a, b) in ours.iter().zip(&reference) {
        let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "MiniLM differs from the numpy reference by {worst}");
    }
}

#[tokio::test(flavor = "current_thread")]
async fn tiny_qwen3_vl_generates_from_image_and_text() {
    let dir = tempfile::tempdir().unwrap();
    tiny::write_tiny_qwen3_vl(dir.path(), 6).unwrap();
    let mut q = Qwen3VlLocal::load(dir.path(), &Device::Cpu).unwrap();
    q.max_pixels = 32 * 24;
    let img = image(3);
    let g1 = q.generate("describe", "the red sofa", Some(&img), 6).unwrap();
    let g2 = q.generate("describe", "the red sofa", Some(&img), 6).unwrap();
    assert_eq!(g1.tokens, g2.tokens, "greedy decoding must be deterministic");
    assert!(g1.tokens.iter().all(|(_, p)| (0.0..=1.0).contains(p)));
    let text_only = q.generate("describe", "the red sofa", None, 6).unwrap();
    assert!(text_only.tokens.len() <= 6);
    // Through the Vlm trait: random weights cannot write JSON, and that is reported as a
    // malformed reply, not a panic.
    let mut jpeg = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let frame = VlmFrame { image: jpeg, meta: None };
    let _caption: String = q.caption(&frame).await.unwrap();
    let entries = vec![MemoryChoice { caption: "a red sofa".into(), timestamp_micros: 0 }];
    match q.select("go to the sofa", &entries, 1_000_000).await {
        Ok(s) => assert_eq!(s.index, 0),
        Err(e) => assert!(matches!(e, ModelError::BadReply { .. }), "{e}"),
    }
}

// --- OpenAI-compatible client against a local server ----------------------------------

/// A minimal HTTP/1.1 server that answers each request with the next canned (status, body)
/// and records the request bodies.
struct FakeServer {
    url: String,
    requests: Arc<Mutex<Vec<serde_json::Value>>>,
}

async fn fake_server(replies: Vec<(u16, String)>) -> FakeServer {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let requests = Arc::new(Mutex::new(Vec::new()));
    let seen = requests.clone();
    let replies = Arc::new(Mutex::new(std::collections::VecDeque::from(replies)));
    tokio::spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else { return };
            let seen = seen.clone();
            let replies = replies.clone();
            tokio::spawn(async move {
                let mut buf = Vec::new();
                let mut chunk = [0u8; 8192];
                let (head_end, len) = loop {
                    let n = sock.read(&mut chunk).await.unwrap_or(0);
                    if n == 0 {
                        return;
                    }
                    buf.extend_from_slice(&chunk[..n]);
                    if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                        let head = String::from_utf8_lossy(&buf[..p]).to_ascii_lowercase();
                        let len = head
                            .lines()
                            .find_map(|l| l.strip_prefix("content-length:"))
                            .and_then(|v| v.trim().parse::<usize>().ok())
                            .unwrap_or(0);
                        break (p + 4, len);
                    }
                };
                while buf.len() < head_end + len {
                    let n = sock.read(&mut chunk).await.unwrap_or(0);
                    if n == 0 {
                        break;
                    }
                    buf.extend_from_slice(&chunk[..n]);
                }
                let body: serde_json::Value =
                    serde_json::from_slice(&buf[head_end..]).unwrap_or(serde_json::Value::Null);
                seen.lock().unwrap().push(body);
                let (status, reply) =
                    replies.lock().unwrap().pop_front().unwrap_or((500, "no more replies".into()));
                let resp = format!(
                    "HTTP/1.1 {status} X\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{reply}",
                    reply.len()
                );
                let _ = sock.write_all(resp.as_bytes()).await;
            });
        }
    });
    FakeServer { url, requests }
}

fn completion(content: &str, logprobs: Option<&[(&str, f64)]>) -> String {
    let mut choice = serde_json::json!({"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"});
    if let Some(lp) = logprobs {
        choice["logprobs"] = serde_json::json!({"content": lp.iter().map(|(t, l)| serde_json::json!({"token": t, "logprob": l, "top_logprobs": []})).collect::<Vec<_>>()});
    }
    serde_json::json!({"id": "x", "object": "chat.completion", "choices": [choice]}).to_string()
}

fn client(url: &str, retries: u32) -> OpenAiVlm {
    OpenAiVlm::new(OpenAiVlmConfig {
        base_url: url.into(),
        model: "tiny".into(),
        api_key: Some("secret".into()),
        timeout_s: 5.0,
        retries,
        ..Default::default()
    })
    .unwrap()
}

#[tokio::test(flavor = "current_thread")]
async fn openai_client_speaks_the_protocol() {
    let select_reply = r#"{"index": 12}"#;
    let server = fake_server(vec![
        (200, completion("A kitchen with a white sink.", None)),
        (200, completion(r#"{"instructions": [{"category": "functional", "text": "I need to wash my hands"}]}"#, None)),
        // {"index": 12} tokenised as `{"`, `index`, `":`, ` 1`, `2`, `}`.
        (200, completion(select_reply, Some(&[("{\"", -0.01), ("index", 0.0), ("\":", 0.0), (" 1", -0.1), ("2", -0.2), ("}", 0.0)]))),
    ])
    .await;
    let vlm = client(&server.url, 0);
    let mut jpeg = Vec::new();
    image(2).write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let cap = vlm.caption(&VlmFrame { image: jpeg, meta: None }).await.unwrap();
    assert_eq!(cap, "A kitchen with a white sink.");
    let ins = vlm.generate_instructions(&["A kitchen with a white sink.".into()], 5).await.unwrap();
    assert_eq!(
        ins,
        vec![VlmInstruction {
            category: InstructionCategory::Functional,
            text: "I need to wash my hands".into()
        }]
    );
    let entries: Vec<MemoryChoice> = (0..20)
        .map(|i| MemoryChoice { caption: format!("place {i}"), timestamp_micros: i * 1_000_000 })
        .collect();
    let s = vlm.select("go to place 12", &entries, 30_000_000).await.unwrap();
    assert_eq!(s.index, 12);
    // " 1" and "2" spell the index: exp(-0.1 - 0.2).
    assert!((s.confidence - (-0.3f32).exp()).abs() < 1e-5, "{}", s.confidence);
    let reqs = server.requests.lock().unwrap().clone();
    let uri = reqs[0]["messages"][1]["content"][0]["image_url"]["url"].as_str().unwrap();
    assert!(uri.starts_with("data:image/jpeg;base64,/9j/"), "{uri:.40}");
    assert_eq!(reqs[2]["logprobs"], serde_json::json!(true));
    assert!(
        reqs[2]["messages"][1]["content"].as_str().unwrap().contains("19. (11 s ago) place 19")
    );
}

#[tokio::test(flavor = "current_thread")]
async fn openai_client_reports_bad_replies_and_retries() {
    // Malformed JSON content, then a 503, then a good answer: with 2 retries it recovers.
    let server = fake_server(vec![
        (200, completion("I think it's the second one", Some(&[]))),
        (503, "overloaded".into()),
        (
            200,
            completion(
                r#"{"index": 1}"#,
                Some(&[("{\"index\": ", -0.5), ("1", -0.05), ("}", 0.0)]),
            ),
        ),
    ])
    .await;
    let entries = vec![
        MemoryChoice { caption: "a".into(), timestamp_micros: 0 },
        MemoryChoice { caption: "b".into(), timestamp_micros: 0 },
    ];
    let s = client(&server.url, 2).select("b", &entries, 0).await.unwrap();
    assert_eq!(s.index, 1);
    assert!((s.confidence - (-0.05f32).exp()).abs() < 1e-5);

    // Without retries each failure is reported with what was wrong.
    let server = fake_server(vec![
        (200, completion(r#"{"index": 7}"#, Some(&[]))),
        (200, completion(r#"{"index": 0}"#, None)),
        (200, "not json at all".into()),
        (401, r#"{"error": "bad key"}"#.into()),
        (200, completion(r#"{"instructions": [{"category": "poetry", "text": "x"}]}"#, None)),
    ])
    .await;
    let vlm = client(&server.url, 0);
    let e = vlm.select("b", &entries, 0).await.unwrap_err().to_string();
    assert!(e.contains("index 7 out of range"), "{e}");
    let e = vlm.select("b", &entries, 0).await.unwrap_err().to_string();
    assert!(e.contains("no logprobs"), "{e}");
    let e = vlm.select("b", &entries, 0).await.unwrap_err().to_string();
    assert!(e.contains("not a chat completion"), "{e}");
    let e = vlm.select("b", &entries, 0).await.unwrap_err().to_string();
    assert!(e.contains("401") && e.contains("bad key"), "{e}");
    let e = vlm.generate_instructions(&["x".into()], 3).await.unwrap_err().to_string();
    assert!(e.contains("unknown instruction category `poetry`"), "{e}");
    // Nothing listening: a clear transport error naming the URL.
    let e =
        client("http://127.0.0.1:9/v1", 0).select("b", &entries, 0).await.unwrap_err().to_string();
    assert!(e.contains("127.0.0.1:9") && e.contains("request failed"), "{e}");
    assert!(
        OpenAiVlm::new(OpenAiVlmConfig { base_url: "localhost:8000".into(), ..Default::default() })
            .is_err()
    );
}

#[tokio::test(flavor = "current_thread")]
async fn builtin_vlm_needs_render_metadata() {
    let e = BuiltinVlm::new()
        .caption(&VlmFrame { image: vec![0xFF, 0xD8], meta: None })
        .await
        .unwrap_err()
        .to_string();
    assert!(e.contains("render metadata") && e.contains("openai"), "{e}");
}
