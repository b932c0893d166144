//! What the command-line tools share about their process.

/// Makes a write to a closed standard output end the process quietly, as other Unix tools do
/// (`vln-client ... | head`), instead of `println!` panicking on the broken pipe. Call it first
/// in `main`, before any thread starts. A no-op off Unix.
pub fn exit_quietly_on_closed_stdout() {
    #[cfg(unix)]
    // SAFETY: SIG_DFL is a valid disposition for SIGPIPE, and no other thread runs yet that
    // could be installing a handler at the same time.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
