//! A small CSV reader: quoted fields (`"(x, y)"`, `""` escapes, quoted newlines), CRLF, a BOM,
//! and blank lines; every record keeps its 1-based line number for error messages.

use super::error::DataError;
use std::path::{Path, PathBuf};

/// One CSV record with the line it starts on.
#[derive(Debug, Clone)]
pub struct Record {
    /// 1-based line number where the record starts.
    pub line: usize,
    /// The fields, unquoted; unquoted fields are trimmed of surrounding whitespace.
    pub fields: Vec<String>,
}

/// A CSV file: its header and its data records.
#[derive(Debug, Clone)]
pub struct Table {
    /// The file it was read from.
    pub path: PathBuf,
    /// Column names from the first record, trimmed.
    pub header: Vec<String>,
    /// The data records (after the header).
    pub rows: Vec<Record>,
}

impl Table {
    /// Reads and parses a CSV file with a header line.
    pub fn read(path: &Path) -> Result<Table, DataError> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        Table::parse(&text, path)
    }

    /// Parses CSV text with a header line; `path` is used in error messages.
    pub fn parse(text: &str, path: &Path) -> Result<Table, DataError> {
        let mut recs = parse_records(text, path)?;
        if recs.is_empty() {
            return Err(DataError::Syntax {
                path: path.to_path_buf(),
                line: 1,
                msg: "empty file: expected a header line".into(),
            });
        }
        let header = recs.remove(0).fields;
        Ok(Table {
            path: path.to_path_buf(),
            header,
            rows: recs,
        })
    }

    /// Index of a column by name (case-insensitive, ignoring surrounding whitespace).
    pub fn col(&self, name: &str) -> Option<usize> {
        self.header
            .iter()
            .position(|h| h.trim().eq_ignore_ascii_case(name))
    }

    /// Index of a required column, or a `MissingColumn` error naming the header line.
    pub fn require(&self, name: &str) -> Result<usize, DataError> {
        self.col(name).ok_or_else(|| DataError::MissingColumn {
            path: self.path.clone(),
            line: 1,
            column: name.to_string(),
        })
    }

    /// A field of a record, or a `MissingColumn` error naming the record's line.
    pub fn field<'a>(&self, rec: &'a Record, col: usize) -> Result<&'a str, DataError> {
        match rec.fields.get(col) {
            Some(s) => Ok(s.as_str()),
            None => Err(DataError::MissingColumn {
                path: self.path.clone(),
                line: rec.line,
                column: self.header[col].clone(),
            }),
        }
    }

    /// A `Syntax` error naming the file and line if a record has more fields than the header
    /// (an unquoted `(x, y)` point, a stray comma) or fewer (a field left out, which would
    /// shift every value after it into the wrong column).
    pub fn check_width(&self, rec: &Record) -> Result<(), DataError> {
        let (n, want) = (rec.fields.len(), self.header.len());
        let msg = if n > want {
            format!(
                "{n} fields but the header has {want} (is a \"(x, y)\" point or a name with a comma unquoted?)"
            )
        } else if n < want {
            format!(
                "{n} fields but the header has {want}: a field is missing, and the values after \
                 it would be read into the wrong columns (leave a field empty with a comma)"
            )
        } else {
            return Ok(());
        };
        Err(DataError::Syntax {
            path: self.path.clone(),
            line: rec.line,
            msg,
        })
    }

    /// A field parsed as a finite number, or a `BadNumber` / `MissingColumn` error.
    pub fn number(&self, rec: &Record, col: usize) -> Result<f32, DataError> {
        let s = self.field(rec, col)?;
        match s.trim().parse::<f32>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(DataError::BadNumber {
                path: self.path.clone(),
                line: rec.line,
                column: self.header[col].clone(),
                value: s.to_string(),
            }),
        }
    }
}

/// Parses CSV text into records (header included), tracking line numbers.
pub fn parse_records(text: &str, path: &Path) -> Result<Vec<Record>, DataError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut out = Vec::new();
    let mut fields: Vec<String> = Vec::new();
    let mut field = String::new();
    let mut quoted = false; // current field was quoted
    let mut in_quotes = false;
    let mut line = 1usize;
    let mut rec_line = 1usize;
    let mut quote_line = 1usize;
    let mut chars = text.chars().peekable();
    let mut at_record_start = true;

    fn end_field(fields: &mut Vec<String>, field: &mut String, quoted: &mut bool) {
        let f = std::mem::take(field);
        fields.push(if *quoted { f } else { f.trim().to_string() });
        *quoted = false;
    }

    while let Some(c) = chars.next() {
        if at_record_start {
            rec_line = line;
            at_record_start = false;
        }
        if in_quotes {
            match c {
                '"' => {
                    if chars.peek() == Some(&'"') {
                        chars.next();
                        field.push('"');
                    } else {
                        in_quotes = false;
                    }
                }
                '\n' => {
                    line += 1;
                    field.push('\n');
                }
                _ => field.push(c),
            }
            continue;
        }
        match c {
            '"' => {
                if !field.trim().is_empty() || quoted {
                    return Err(DataError::Syntax {
                        path: path.to_path_buf(),
                        line,
                        msg: "stray quote inside an unquoted field".into(),
                    });
                }
                field.clear();
                quoted = true;
                in_quotes = true;
                quote_line = line;
            }
            ',' => end_field(&mut fields, &mut field, &mut quoted),
            '\r' => {}
            '\n' => {
                end_field(&mut fields, &mut field, &mut quoted);
                let blank = fields.len() == 1 && fields[0].is_empty();
                if !blank {
                    out.push(Record {
                        line: rec_line,
                        fields: std::mem::take(&mut fields),
                    });
                }
                fields.clear();
                line += 1;
                at_record_start = true;
            }
            _ => {
                if quoted && !c.is_whitespace() {
                    return Err(DataError::Syntax {
                        path: path.to_path_buf(),
                        line,
                        msg: "text after a closing quote".into(),
                    });
                }
                if !quoted {
                    field.push(c);
                }
            }
        }
    }
    if in_quotes {
        return Err(DataError::Syntax {
            path: path.to_path_buf(),
            line: quote_line,
            msg: "unterminated quoted field".into(),
        });
    }
    if !at_record_start {
        end_field(&mut fields, &mut field, &mut quoted);
        let blank = fields.len() == 1 && fields[0].is_empty();
        if !blank {
            out.push(Record {
                line: rec_line,
                fields,
            });
        }
    }
    Ok(out)
}

/// Parses a point written as `"(x, y)"` (parentheses optional).
pub fn parse_point(s: &str) -> Option<(f32, f32)> {
    let t = s.trim();
    let t = t.strip_prefix('(').unwrap_or(t);
    let t = t.strip_suffix(')').unwrap_or(t);
    let mut it = t.split(',');
    let x = it.next()?.trim().parse::<f32>().ok()?;
    let y = it.next()?.trim().parse::<f32>().ok()?;
    if it.next().is_some() || !x.is_finite() || !y.is_finite() {
        return None;
    }
    Some((x, y))
}

/// Quotes a field for writing if it contains a comma, quote or newline.
pub fn quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoted_points_and_lines() {
        let t = "a,b,c\r\n\r\nx,\"(1.5, 2)\",\"say \"\"hi\"\"\"\n\"multi\nline\",2,3\nlast,1,2";
        let recs = parse_records(t, Path::new("t.csv")).unwrap();
        assert_eq!(recs.len(), 4);
        assert_eq!(recs[1].line, 3);
        assert_eq!(recs[1].fields, vec!["x", "(1.5, 2)", "say \"hi\""]);
        assert_eq!(recs[2].line, 4);
        assert_eq!(recs[2].fields[0], "multi\nline");
        assert_eq!(recs[3].line, 6);
        assert_eq!(parse_point(&recs[1].fields[1]), Some((1.5, 2.0)));
        assert_eq!(parse_point("(1, x)"), None);
    }

    #[test]
    fn unterminated_quote_names_line() {
        let e = parse_records("a,b\n1,\"2\n", Path::new("t.csv")).unwrap_err();
        assert_eq!(e.line(), Some(2));
    }
}
