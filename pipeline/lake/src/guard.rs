//! The lake API's edge against panics inside Lance.
//!
//! Lance 14 still has unchecked arithmetic on some damaged manifests (a truncated latest
//! manifest is a subtract-with-overflow panic in `Dataset::load_manifest` in builds with
//! overflow checks, which `tuned` is). A damaged table is a fault to report by name, not a
//! crash, so the calls that read a table's manifest run through [`caught`]: a panic while
//! it is polled is caught, not printed, and comes back as its message.

use std::cell::Cell;
use std::future::Future;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::pin::Pin;
use std::sync::Once;
use std::task::{Context, Poll};

thread_local! {
    static QUIET: Cell<bool> = const { Cell::new(false) };
}

/// Wraps the panic hook once: panics while a [`caught`] future is polled on this thread are
/// not printed; every other panic goes to the previous hook as before.
fn install_quiet_hook() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(Cell::get) {
                previous(info);
            }
        }));
    });
}

/// A future polled with panics caught (see the module docs).
struct Caught<F: Future>(Pin<Box<F>>);

impl<F: Future> Future for Caught<F> {
    type Output = Result<F::Output, String>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let was_quiet = QUIET.with(|q| q.replace(true));
        let polled = catch_unwind(AssertUnwindSafe(|| self.0.as_mut().poll(cx)));
        QUIET.with(|q| q.set(was_quiet));
        match polled {
            Ok(Poll::Ready(v)) => Poll::Ready(Ok(v)),
            Ok(Poll::Pending) => Poll::Pending,
            Err(payload) => Poll::Ready(Err(panic_text(payload.as_ref()))),
        }
    }
}

/// Runs `fut`, turning a panic inside it into `Err(message)`.
pub(crate) async fn caught<F: Future>(fut: F) -> Result<F::Output, String> {
    install_quiet_hook();
    Caught(Box::pin(fut)).await
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    let text = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into());
    format!("Lance could not read it: {text}")
}

/// A Lance error's text without the source location Lance appends (`, /root/.cargo/
/// registry/.../src/local.rs:273:40`) and without the lines after the first: the part a
/// user can act on.
pub(crate) fn lance_reason(e: &dyn std::fmt::Display) -> String {
    let text = e.to_string();
    let line = text.lines().next().unwrap_or(&text);
    match line.find(", /") {
        Some(at) if line[at..].contains(".rs:") => line[..at].to_string(),
        _ => line.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_panic_inside_is_returned_as_its_message() {
        let r = caught(async {
            let v: Vec<u64> = vec![];
            #[allow(clippy::indexing_slicing)]
            v[3]
        })
        .await;
        assert!(r.unwrap_err().contains("index out of bounds"));
        assert_eq!(caught(async { 7 }).await, Ok(7));
    }

    #[test]
    fn the_source_location_is_cut_from_a_lance_error() {
        let e = "Not found: tmp/l/observations.lance/data/x.lance, /root/.cargo/registry/src/i/lance-io-14.0.2/src/local.rs:273:40";
        assert_eq!(lance_reason(&e), "Not found: tmp/l/observations.lance/data/x.lance");
        assert_eq!(lance_reason(&"plain, with a comma"), "plain, with a comma");
    }
}
