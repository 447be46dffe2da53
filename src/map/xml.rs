//! A small, strict XML reader for OSM files.
//!
//! OSM XML uses elements, attributes, comments and the XML declaration; nothing else. This reader accepts exactly
//! that and refuses document type declarations outright (so entity-expansion bombs cannot exist), unknown entity
//! references, CDATA, unbalanced tags and over-deep nesting. It is a pull tokenizer over a byte slice with
//! bounded work per byte; every error carries its byte offset and line.

use std::fmt;

/// Bounds on the document.
#[derive(Clone, Copy, Debug)]
pub struct XmlLimits {
    pub max_depth: usize,
    pub max_attributes: usize,
    pub max_name: usize,
    pub max_value: usize,
}

impl Default for XmlLimits {
    fn default() -> Self {
        XmlLimits {
            max_depth: 16,
            max_attributes: 64,
            max_name: 256,
            max_value: 64 * 1024,
        }
    }
}

/// Why the document was rejected.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct XmlError {
    pub line: usize,
    pub offset: usize,
    pub message: String,
}

impl fmt::Display for XmlError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "XML line {} (byte {}): {}",
            self.line, self.offset, self.message
        )
    }
}

impl std::error::Error for XmlError {}

/// One parsed event.
#[derive(Debug, PartialEq)]
pub enum Event<'a> {
    /// `<name a="v" ...>` (`empty` for `<name .../>`, which has no matching [`Event::End`]).
    Start {
        name: &'a str,
        attrs: Vec<(&'a str, String)>,
        empty: bool,
    },
    /// `</name>`.
    End { name: &'a str },
    /// End of the document.
    Eof,
}

/// A pull reader.
pub struct Reader<'a> {
    src: &'a str,
    pos: usize,
    stack: Vec<&'a str>,
    limits: XmlLimits,
    seen_root: bool,
    /// Line-number cache for [`Reader::line`]: newlines before byte `.0` are `.1` (positions only move forward,
    /// so counting resumes where it stopped instead of rescanning the document).
    line_cache: std::cell::Cell<(usize, usize)>,
}

fn is_name_char(c: u8) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, b'_' | b'-' | b'.' | b':')
}

impl<'a> Reader<'a> {
    pub fn new(src: &'a str, limits: XmlLimits) -> Self {
        // A byte-order mark is allowed before the declaration.
        let pos = if src.starts_with('\u{feff}') { 3 } else { 0 };
        Reader {
            src,
            pos,
            stack: Vec::new(),
            limits,
            seen_root: false,
            line_cache: std::cell::Cell::new((0, 0)),
        }
    }

    fn err(&self, at: usize, message: impl Into<String>) -> XmlError {
        XmlError {
            line: self.line_at(at),
            offset: at,
            message: message.into(),
        }
    }

    fn line_at(&self, at: usize) -> usize {
        let at = at.min(self.src.len());
        let (mut from, mut count) = self.line_cache.get();
        if at < from {
            (from, count) = (0, 0);
        }
        count += self.src.as_bytes()[from..at]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        self.line_cache.set((at, count));
        1 + count
    }

    fn bytes(&self) -> &'a [u8] {
        self.src.as_bytes()
    }

    fn skip_ws(&mut self) {
        while self.pos < self.src.len() && self.bytes()[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }

    fn name(&mut self) -> Result<&'a str, XmlError> {
        let start = self.pos;
        while self.pos < self.src.len() && is_name_char(self.bytes()[self.pos]) {
            self.pos += 1;
        }
        if self.pos == start {
            return Err(self.err(start, "expected a name"));
        }
        if self.pos - start > self.limits.max_name {
            return Err(self.err(start, "name too long"));
        }
        Ok(&self.src[start..self.pos])
    }

    /// Decodes the five predefined entities and character references; anything else is an error.
    fn unescape(&self, raw: &str, at: usize) -> Result<String, XmlError> {
        if !raw.contains('&') {
            return Ok(raw.to_string());
        }
        let mut out = String::with_capacity(raw.len());
        let mut rest = raw;
        while let Some(i) = rest.find('&') {
            out.push_str(&rest[..i]);
            let tail = &rest[i..];
            let end = tail
                .find(';')
                .filter(|&e| e <= 12)
                .ok_or_else(|| self.err(at, "unterminated entity reference"))?;
            let ent = &tail[1..end];
            let c = match ent {
                "amp" => '&',
                "lt" => '<',
                "gt" => '>',
                "quot" => '"',
                "apos" => '\'',
                _ if ent.starts_with("#x") => u32::from_str_radix(&ent[2..], 16)
                    .ok()
                    .and_then(char::from_u32)
                    .ok_or_else(|| self.err(at, format!("bad character reference &{ent};")))?,
                _ if ent.starts_with('#') => ent[1..]
                    .parse::<u32>()
                    .ok()
                    .and_then(char::from_u32)
                    .ok_or_else(|| self.err(at, format!("bad character reference &{ent};")))?,
                _ => {
                    return Err(self.err(
                        at,
                        format!("unknown entity &{ent}; (DTD entities are not supported)"),
                    ))
                }
            };
            out.push(c);
            rest = &tail[end + 1..];
        }
        out.push_str(rest);
        Ok(out)
    }

    /// The next element event.
    pub fn next(&mut self) -> Result<Event<'a>, XmlError> {
        loop {
            // Text between elements must be whitespace (OSM has no character data).
            let start = self.pos;
            while self.pos < self.src.len() && self.bytes()[self.pos] != b'<' {
                if !self.bytes()[self.pos].is_ascii_whitespace() {
                    return Err(self.err(self.pos, "unexpected character data"));
                }
                self.pos += 1;
            }
            let _ = start;
            if self.pos >= self.src.len() {
                if let Some(open) = self.stack.last() {
                    return Err(self.err(self.pos, format!("document ends inside <{open}>")));
                }
                if !self.seen_root {
                    return Err(self.err(self.pos, "no root element"));
                }
                return Ok(Event::Eof);
            }
            let tag = self.pos;
            let rest = &self.src[tag..];
            if rest.starts_with("<?") {
                let end = rest
                    .find("?>")
                    .ok_or_else(|| self.err(tag, "unterminated processing instruction"))?;
                self.pos = tag + end + 2;
                continue;
            }
            if rest.starts_with("<!--") {
                let end = rest[4..]
                    .find("-->")
                    .ok_or_else(|| self.err(tag, "unterminated comment"))?;
                self.pos = tag + 4 + end + 3;
                continue;
            }
            if rest.starts_with("<!DOCTYPE") || rest.starts_with("<!ENTITY") {
                return Err(self.err(
                    tag,
                    "document type declarations are not accepted (no DTD, no entities)",
                ));
            }
            if rest.starts_with("<![CDATA[") || rest.starts_with("<!") {
                return Err(self.err(tag, "unsupported markup declaration"));
            }
            if rest.starts_with("</") {
                self.pos = tag + 2;
                let name = self.name()?;
                self.skip_ws();
                if self.pos >= self.src.len() || self.bytes()[self.pos] != b'>' {
                    return Err(self.err(self.pos, "expected '>'"));
                }
                self.pos += 1;
                match self.stack.pop() {
                    Some(open) if open == name => return Ok(Event::End { name }),
                    Some(open) => return Err(self.err(tag, format!("</{name}> closes <{open}>"))),
                    None => return Err(self.err(tag, format!("</{name}> without an open element"))),
                }
            }
            self.pos = tag + 1;
            let name = self.name()?;
            if self.stack.is_empty() && self.seen_root {
                return Err(self.err(tag, "a second root element"));
            }
            let mut attrs: Vec<(&'a str, String)> = Vec::new();
            loop {
                let before = self.pos;
                self.skip_ws();
                if self.pos >= self.src.len() {
                    return Err(self.err(tag, format!("unterminated <{name}>")));
                }
                match self.bytes()[self.pos] {
                    b'/' => {
                        if self.bytes().get(self.pos + 1) != Some(&b'>') {
                            return Err(self.err(self.pos, "expected '/>'"));
                        }
                        self.pos += 2;
                        self.seen_root = true;
                        if self.stack.len() + 1 > self.limits.max_depth {
                            return Err(self.err(tag, "elements nested too deeply"));
                        }
                        return Ok(Event::Start {
                            name,
                            attrs,
                            empty: true,
                        });
                    }
                    b'>' => {
                        self.pos += 1;
                        self.seen_root = true;
                        if self.stack.len() + 1 > self.limits.max_depth {
                            return Err(self.err(tag, "elements nested too deeply"));
                        }
                        self.stack.push(name);
                        return Ok(Event::Start {
                            name,
                            attrs,
                            empty: false,
                        });
                    }
                    _ => {
                        if self.pos == before {
                            return Err(
                                self.err(self.pos, "expected whitespace before an attribute")
                            );
                        }
                        let an = self.name()?;
                        self.skip_ws();
                        if self.bytes().get(self.pos) != Some(&b'=') {
                            return Err(
                                self.err(self.pos, format!("attribute {an} without a value"))
                            );
                        }
                        self.pos += 1;
                        self.skip_ws();
                        let q = *self
                            .bytes()
                            .get(self.pos)
                            .ok_or_else(|| self.err(self.pos, "unterminated attribute"))?;
                        if q != b'"' && q != b'\'' {
                            return Err(self.err(self.pos, "attribute value must be quoted"));
                        }
                        let vstart = self.pos + 1;
                        let vend = self.src[vstart..]
                            .find(q as char)
                            .map(|e| vstart + e)
                            .ok_or_else(|| self.err(vstart, "unterminated attribute value"))?;
                        if vend - vstart > self.limits.max_value {
                            return Err(self.err(vstart, format!("attribute {an} is too long")));
                        }
                        let raw = &self.src[vstart..vend];
                        if raw.contains('<') {
                            return Err(self.err(vstart, "'<' in an attribute value"));
                        }
                        if attrs.iter().any(|(n, _)| *n == an) {
                            return Err(self.err(vstart, format!("attribute {an} given twice")));
                        }
                        if attrs.len() >= self.limits.max_attributes {
                            return Err(self.err(vstart, "too many attributes"));
                        }
                        attrs.push((an, self.unescape(raw, vstart)?));
                        self.pos = vend + 1;
                    }
                }
            }
        }
    }

    /// Line of the current position (for errors raised by the caller).
    pub fn line(&self) -> usize {
        self.err(self.pos, "").line
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all(src: &str) -> Result<Vec<String>, XmlError> {
        let mut r = Reader::new(src, XmlLimits::default());
        let mut out = Vec::new();
        loop {
            match r.next()? {
                Event::Eof => return Ok(out),
                Event::Start { name, attrs, empty } => out.push(format!(
                    "<{name}{}{}>",
                    attrs
                        .iter()
                        .map(|(k, v)| format!(" {k}={v}"))
                        .collect::<String>(),
                    if empty { "/" } else { "" }
                )),
                Event::End { name } => out.push(format!("</{name}>")),
            }
        }
    }

    #[test]
    fn parses_osm_shapes() {
        let doc = "<?xml version='1.0'?>\n<!-- c -->\n<osm a='1'>\n <node id=\"5\" v='x &amp; y &#65;'/>\n</osm>\n";
        assert_eq!(
            all(doc).unwrap(),
            ["<osm a=1>", "<node id=5 v=x & y A/>", "</osm>"]
        );
    }

    #[test]
    fn refuses_what_osm_does_not_need() {
        for (doc, want) in [
            ("<!DOCTYPE x [<!ENTITY a 'b'>]><osm/>", "document type"),
            ("<osm v='&lol;'/>", "unknown entity"),
            ("<osm><a></b></osm>", "closes"),
            ("<osm>text</osm>", "character data"),
            ("<osm a='1' a='2'/>", "twice"),
            ("<osm/><osm/>", "second root"),
            ("<osm>", "ends inside"),
            ("", "no root"),
            ("<osm a=1/>", "quoted"),
        ] {
            let e = all(doc).unwrap_err();
            assert!(e.message.contains(want), "{doc}: {e}");
        }
        let deep = format!("{}{}", "<a>".repeat(40), "</a>".repeat(40));
        assert!(all(&deep).unwrap_err().message.contains("deeply"));
    }
}
