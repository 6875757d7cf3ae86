//! The operator of a table with fewer axes: the person who re-mounts the IMU in its cube when a step needs
//! it. The sequencer asks ([`Prompt`]) and waits for the answer ([`Reply`]); who answers is the front end's
//! business: the terminal (`run --operator stdin`), or the TUI's panel.
//!
//! The sequencer never takes a confirmation on trust: it checks the new mount against gravity and asks again
//! with the reason when the IMU is not as the step needs (see `sequencer::remount`).

use tokio::io::{AsyncBufReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::mpsc;

/// How a run gets its re-mounts confirmed (`run --operator stdin|fail`; another `--operator` value is the
/// station operator's name, see `conclude::production::ProductionArgs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OperatorMode {
    /// Print each instruction on stderr and read the confirmation (Enter) from stdin.
    Stdin,
    /// Refuse, before anything moves, a procedure that needs a re-mount.
    Fail,
}

/// What the sequencer asks.
#[derive(Debug, Clone, PartialEq)]
pub struct Prompt {
    /// The step (1-based index) the re-mount is for.
    pub step: u32,
    pub instruction: String,
    /// Why the previous confirmation was refused ("+x is up, expected +y ..."), when it was.
    pub refused: Option<String>,
}

/// The operator's answer.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// The IMU is mounted as asked.
    Done,
    /// The operator gives up: the run stops (the table stays at rest), with this reason.
    Abort(String),
}

/// The sequencer's end.
pub struct OperatorLink {
    pub prompts: mpsc::UnboundedSender<Prompt>,
    pub replies: mpsc::UnboundedReceiver<Reply>,
}

/// The operator's end.
pub struct OperatorDesk {
    pub prompts: mpsc::UnboundedReceiver<Prompt>,
    pub replies: mpsc::UnboundedSender<Reply>,
}

pub fn pair() -> (OperatorLink, OperatorDesk) {
    let (ptx, prx) = mpsc::unbounded_channel();
    let (rtx, rrx) = mpsc::unbounded_channel();
    (
        OperatorLink {
            prompts: ptx,
            replies: rrx,
        },
        OperatorDesk {
            prompts: prx,
            replies: rtx,
        },
    )
}

/// The text a prompt is shown as at the terminal.
pub fn prompt_text(p: &Prompt) -> String {
    let refused = p
        .refused
        .as_ref()
        .map(|r| format!("operator: step {}: refused: {r}\n", p.step))
        .unwrap_or_default();
    format!(
        "{refused}operator: step {}: the table is at rest with its servo off. Please {}. Then press Enter \
         (or type `abort`).\n",
        p.step, p.instruction
    )
}

/// Answers prompts at a terminal: each is written to `out`, then a line of `input` confirms it (`abort`, or
/// the end of the input, gives up).
pub async fn serve_lines<R, W>(mut desk: OperatorDesk, input: R, mut out: W)
where
    R: tokio::io::AsyncBufRead + Unpin,
    W: AsyncWrite + Unpin,
{
    let mut lines = input.lines();
    while let Some(p) = desk.prompts.recv().await {
        let _ = out.write_all(prompt_text(&p).as_bytes()).await;
        let _ = out.flush().await;
        let reply = match lines.next_line().await {
            Ok(Some(l)) if l.trim().eq_ignore_ascii_case("abort") => Reply::Abort("the operator typed `abort`".into()),
            Ok(Some(_)) => Reply::Done,
            Ok(None) => Reply::Abort("stdin closed before the operator confirmed the re-mount".into()),
            Err(e) => Reply::Abort(format!("stdin: {e}")),
        };
        if desk.replies.send(reply).is_err() {
            return;
        }
    }
}

/// `run --operator stdin`: prompts on stderr, confirmations from stdin.
pub fn stdin() -> OperatorLink {
    let (link, desk) = pair();
    tokio::spawn(serve_lines(
        desk,
        tokio::io::BufReader::new(tokio::io::stdin()),
        tokio::io::stderr(),
    ));
    link
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn each_prompt_is_written_then_one_line_answers_it_and_the_end_of_input_aborts() {
        let (mut link, desk) = pair();
        let (out_w, mut out_r) = tokio::io::duplex(4096);
        let input: &[u8] = b"\nabort\n";
        tokio::spawn(serve_lines(desk, input, out_w));
        let p = Prompt {
            step: 25,
            instruction: "turn the cube so that the IMU's +x axis points up".into(),
            refused: None,
        };
        link.prompts.send(p.clone()).unwrap();
        assert_eq!(link.replies.recv().await, Some(Reply::Done));
        link.prompts
            .send(Prompt {
                refused: Some("+y is up, expected +x".into()),
                ..p.clone()
            })
            .unwrap();
        assert!(matches!(link.replies.recv().await, Some(Reply::Abort(w)) if w.contains("abort")));
        link.prompts.send(p).unwrap();
        assert!(matches!(link.replies.recv().await, Some(Reply::Abort(w)) if w.contains("stdin closed")));
        drop(link);
        let mut text = String::new();
        tokio::io::AsyncReadExt::read_to_string(&mut out_r, &mut text)
            .await
            .unwrap();
        assert!(text.contains("operator: step 25: the table is at rest with its servo off. Please turn the cube"));
        assert!(text.contains("operator: step 25: refused: +y is up, expected +x\n"));
    }
}
