//! Checked-in generated files (the C header, the no_std fixture): a test regenerates the text and compares it with
//! the file; `TRAJGRAPH_BLESS=1` writes the new text first (temporary file, then rename).

use std::path::Path;

/// Fails, naming `regenerate` (the command that rewrites it), when `path` does not hold exactly `want`.
pub fn check_generated(path: &Path, want: &str, regenerate: &str) {
    if std::env::var_os("TRAJGRAPH_BLESS").is_some_and(|v| !v.is_empty()) {
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, want).unwrap();
        std::fs::rename(&tmp, path).unwrap();
    }
    let have = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        have == want,
        "{} is stale: regenerate it with `{regenerate}` and commit it",
        path.display()
    );
}
