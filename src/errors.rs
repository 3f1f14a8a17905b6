//! How errors are worded for a person: [`io_reason`] says what an I/O error means in a few words, and
//! [`error_text`] prints an error and its causes on one line, each cause once.
//!
//! Wording only: no error types of their own live here.

/// What an I/O error means, in a few words (`not found`, `permission denied`, `is a directory`, ...); the
/// operating system's own text for the rest. Error messages that name a file use it after the path.
pub fn io_reason(e: &std::io::Error) -> String {
    use std::io::ErrorKind::*;
    match e.kind() {
        NotFound => "not found".into(),
        PermissionDenied => "permission denied".into(),
        IsADirectory => "is a directory".into(),
        NotADirectory => "a part of the path is not a directory".into(),
        AlreadyExists => "already exists".into(),
        UnexpectedEof => "ends early (truncated)".into(),
        ReadOnlyFilesystem => "read-only file system".into(),
        StorageFull => "no space left on the device".into(),
        _ => e.to_string(),
    }
}

/// An error and its causes as one line, each cause once: a cause whose text (or, for an I/O error, whose
/// meaning in [`io_reason`]'s words) the message before it already holds is left out. Our errors name the file
/// and say what the operating system said, so printing their I/O source again would only repeat it.
pub fn error_text(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = String::new();
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cause {
        let msg = c.to_string();
        let io = c.downcast_ref::<std::io::Error>().map(io_reason);
        if !(out.contains(&msg) || io.is_some_and(|r| out.contains(&r))) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&msg);
        }
        cause = c.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {}", io_reason(.source))]
    struct Named {
        path: String,
        #[source]
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("reading the source scan")]
    struct Outer(#[source] Named);

    #[test]
    fn each_cause_is_stated_once() {
        let e = Outer(Named {
            path: "a.bin".into(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
        assert_eq!(error_text(&e), "reading the source scan: a.bin: not found");
        // An error that repeats its source's text in its own message.
        #[derive(Debug, thiserror::Error)]
        #[error("x.toml: {0}")]
        struct Doubled(#[source] std::io::Error);
        let e = Doubled(std::io::Error::from_raw_os_error(2));
        assert_eq!(
            error_text(&e),
            "x.toml: No such file or directory (os error 2)"
        );
        // A bare I/O cause under a context that does not word it is kept.
        let e = Outer(Named {
            path: "b".into(),
            source: std::io::Error::other("disk on fire"),
        });
        assert_eq!(error_text(&e), "reading the source scan: b: disk on fire");
    }
}
