//! A fixed-capacity string for tensor names, so that names can be formatted without `alloc`.

use core::fmt;

/// Longest tensor name the engine forms (the longest real one is about 50 bytes).
pub const NAME_CAP: usize = 96;

/// A stack-allocated UTF-8 string of at most [`NAME_CAP`] bytes.
#[derive(Clone, Copy)]
pub struct NameBuf {
    buf: [u8; NAME_CAP],
    len: usize,
}

impl NameBuf {
    pub const fn new() -> Self {
        NameBuf {
            buf: [0; NAME_CAP],
            len: 0,
        }
    }

    pub fn as_str(&self) -> &str {
        // Only whole `&str`s are ever appended, so the prefix is valid UTF-8.
        core::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Formats `args` into a fresh buffer.
    ///
    /// # Panics
    /// If the name is longer than [`NAME_CAP`] (a programming error: names come from the schema).
    #[track_caller]
    pub fn format(args: fmt::Arguments<'_>) -> NameBuf {
        let mut n = NameBuf::new();
        fmt::write(&mut n, args).expect("tensor name longer than NAME_CAP");
        n
    }
}

impl Default for NameBuf {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Write for NameBuf {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let end = self.len + s.len();
        if end > NAME_CAP {
            return Err(fmt::Error);
        }
        self.buf[self.len..end].copy_from_slice(s.as_bytes());
        self.len = end;
        Ok(())
    }
}

impl fmt::Display for NameBuf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl fmt::Debug for NameBuf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl PartialEq for NameBuf {
    fn eq(&self, other: &NameBuf) -> bool {
        self.as_str() == other.as_str()
    }
}

impl Eq for NameBuf {}

impl PartialEq<str> for NameBuf {
    fn eq(&self, other: &str) -> bool {
        self.as_str() == other
    }
}

/// `NameBuf::format(format_args!(...))`.
#[macro_export]
macro_rules! name {
    ($($arg:tt)*) => {
        $crate::name::NameBuf::format(core::format_args!($($arg)*))
    };
}
