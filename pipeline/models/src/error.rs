/// The one error type of the models crate. Each variant names the thing and, where there is
/// one, the fix.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model folder `{path}` is missing {what}; {fix}")]
    Missing { path: String, what: String, fix: String },
    #[error("model at `{path}` is unusable: {reason}")]
    Invalid { path: String, reason: String },
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("image: {0}")]
    Image(#[from] image::ImageError),
    #[error("I/O error at `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("VLM server {url}: {reason}")]
    Server { url: String, reason: String },
    #[error("VLM reply could not be used ({reason}); the reply was: {reply}")]
    BadReply { reason: String, reply: String },
    #[error("{model} cannot {what}: {reason}")]
    Unsupported { model: String, what: String, reason: String },
    #[error("bad input: {0}")]
    Input(String),
}

impl ModelError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io { path: path.display().to_string(), source }
    }
}
