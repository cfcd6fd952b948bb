//! A YAML tree that remembers where every node came from, and a serde `Deserializer` over it.
//!
//! Why not `serde_yaml_ng::Value`: it drops positions, so an error found after parsing (an
//! unknown stage type, a bad input id, an option a stage rejects) could not name its
//! line:column (the problem Vector's issue #23008 describes). Why not `marked-yaml`: we need
//! our own node type anyway for `${param}` substitution that keeps types and positions, and
//! `yaml-rust2`'s event parser gives every event a marker, which is all a tree needs. Scalars
//! are resolved with the YAML 1.2 core schema (what serde_yaml does), and the deserializer
//! tags each error with the position of the innermost node that caused it.

use std::fmt;
use std::path::Path;
use std::sync::Arc;

use serde::de::{self, DeserializeSeed, IntoDeserializer, Visitor};
use yaml_rust2::parser::{Event, Parser};
use yaml_rust2::scanner::{Marker, TScalarStyle};

/// Where a node starts: file, line and column (both 1-based).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mark {
    pub file: Arc<str>,
    pub line: usize,
    pub col: usize,
}

impl Mark {
    pub fn new(file: &Arc<str>, line: usize, col: usize) -> Self {
        Mark {
            file: file.clone(),
            line,
            col,
        }
    }
}

impl fmt::Display for Mark {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}:{}", self.file, self.line, self.col)
    }
}

/// A YAML value with the position of its first character.
#[derive(Clone, Debug)]
pub struct Node {
    pub value: Value,
    pub mark: Mark,
}

#[derive(Clone, Debug)]
pub enum Value {
    Null,
    Bool(bool),
    Int(i64),
    Float(f64),
    /// `plain` is false for quoted and block scalars (they are always strings).
    Str {
        text: String,
        plain: bool,
    },
    Seq(Vec<Node>),
    /// Keys in file order; duplicates are kept so callers can report them.
    Map(Vec<(Node, Node)>),
}

impl Node {
    pub fn new(value: Value, mark: Mark) -> Self {
        Node { value, mark }
    }

    /// The node's kind for error messages.
    pub fn kind(&self) -> &'static str {
        match &self.value {
            Value::Null => "null",
            Value::Bool(_) => "a boolean",
            Value::Int(_) => "an integer",
            Value::Float(_) => "a number",
            Value::Str { .. } => "a string",
            Value::Seq(_) => "a list",
            Value::Map(_) => "a map",
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match &self.value {
            Value::Str { text, .. } => Some(text),
            _ => None,
        }
    }

    pub fn as_map(&self) -> Option<&[(Node, Node)]> {
        match &self.value {
            Value::Map(m) => Some(m),
            _ => None,
        }
    }

    /// The scalar as text (`None` for lists and maps); what `${name}` inside a longer string
    /// turns into.
    pub fn scalar_text(&self) -> Option<String> {
        Some(match &self.value {
            Value::Null => String::new(),
            Value::Bool(b) => b.to_string(),
            Value::Int(i) => i.to_string(),
            Value::Float(x) => x.to_string(),
            Value::Str { text, .. } => text.clone(),
            Value::Seq(_) | Value::Map(_) => return None,
        })
    }

    /// The value of `key` in a map node (the last one if the key is repeated).
    pub fn get(&self, key: &str) -> Option<&Node> {
        self.as_map()?
            .iter()
            .rev()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
    }

    /// A node from JSON, marked `<json>:1:1` (tests and tools that build options in code).
    pub fn from_json(value: &serde_json::Value) -> Node {
        use serde_json::Value as J;
        let mark = Mark::new(&Arc::from("<json>"), 1, 1);
        let value = match value {
            J::Null => Value::Null,
            J::Bool(b) => Value::Bool(*b),
            J::Number(n) => match n.as_i64() {
                Some(i) => Value::Int(i),
                None => Value::Float(n.as_f64().unwrap_or(f64::NAN)),
            },
            J::String(s) => Value::Str {
                text: s.clone(),
                plain: false,
            },
            J::Array(a) => Value::Seq(a.iter().map(Node::from_json).collect()),
            J::Object(o) => Value::Map(
                o.iter()
                    .map(|(k, v)| {
                        let key = Value::Str {
                            text: k.clone(),
                            plain: true,
                        };
                        (Node::new(key, mark.clone()), Node::from_json(v))
                    })
                    .collect(),
            ),
        };
        Node::new(value, mark)
    }

    /// The node as JSON (for report.json).
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::Value as J;
        match &self.value {
            Value::Null => J::Null,
            Value::Bool(b) => J::Bool(*b),
            Value::Int(i) => J::from(*i),
            Value::Float(x) => serde_json::Number::from_f64(*x).map_or(J::Null, J::Number),
            Value::Str { text, .. } => J::String(text.clone()),
            Value::Seq(s) => J::Array(s.iter().map(Node::to_json).collect()),
            Value::Map(m) => J::Object(
                m.iter()
                    .map(|(k, v)| (k.scalar_text().unwrap_or_default(), v.to_json()))
                    .collect(),
            ),
        }
    }
}

/// A YAML syntax error (or a construct we refuse, e.g. a non-scalar map key).
#[derive(Clone, Debug)]
pub struct SyntaxError {
    pub mark: Mark,
    pub message: String,
}

/// Parses one YAML document. `file` names the source in marks. An empty document is `Null`.
pub fn parse(text: &str, file: &Arc<str>) -> Result<Node, SyntaxError> {
    let mut parser = Parser::new_from_str(text);
    let mut builder = Builder {
        file: file.clone(),
        stack: vec![],
        anchors: vec![],
        root: None,
        nodes: 0,
    };
    loop {
        let (event, marker) = parser.next_token().map_err(|e| SyntaxError {
            mark: builder.mark(e.marker()),
            message: e.info().to_string(),
        })?;
        match event {
            Event::StreamEnd => break,
            Event::DocumentStart if builder.root.is_some() => {
                return Err(SyntaxError {
                    mark: builder.mark(&marker),
                    message: "more than one YAML document (`---`) in a pipeline file".into(),
                });
            }
            _ => builder.event(event, &marker)?,
        }
    }
    Ok(builder
        .root
        .unwrap_or_else(|| Node::new(Value::Null, Mark::new(file, 1, 1))))
}

/// The largest pipeline (or calibration) file read, bytes.
pub const MAX_DOCUMENT_BYTES: u64 = 16 << 20;
/// The most nodes a document may expand to, aliases counted at each use: an alias bomb
/// (`a: &a [x, x]`, `b: &b [*a, *a]`, ...) is refused instead of exhausting the memory.
pub const MAX_NODES: usize = 1_000_000;

/// Reads and parses a file (a regular file of at most [`MAX_DOCUMENT_BYTES`]).
pub fn parse_file(path: &Path) -> Result<Node, SyntaxError> {
    let file: Arc<str> = path.display().to_string().into();
    let bytes =
        crate::input::read_limited(path, "the pipeline file", MAX_DOCUMENT_BYTES).map_err(|e| {
            SyntaxError {
                mark: Mark::new(&file, 1, 1),
                message: match e {
                    crate::StageError::File { message, .. } => message,
                    e => e.to_string(),
                },
            }
        })?;
    let text = String::from_utf8(bytes).map_err(|e| SyntaxError {
        mark: Mark::new(&file, 1, 1),
        message: format!(
            "not UTF-8 text (byte offset {})",
            e.utf8_error().valid_up_to()
        ),
    })?;
    parse(&text, &file)
}

enum Open {
    Seq(Vec<Node>, Mark, usize),
    Map(Vec<(Node, Node)>, Option<Node>, Mark, usize),
}

struct Builder {
    file: Arc<str>,
    stack: Vec<Open>,
    /// Anchored nodes with their size in nodes.
    anchors: Vec<(usize, Node, usize)>,
    root: Option<Node>,
    /// Nodes built so far, an alias counting as the size of its target.
    nodes: usize,
}

impl Builder {
    fn mark(&self, m: &Marker) -> Mark {
        // yaml-rust2 0.13 markers: line is 1-based, column 0-based (despite its docs).
        Mark::new(&self.file, m.line().max(1), m.col() + 1)
    }

    fn event(&mut self, event: Event, marker: &Marker) -> Result<(), SyntaxError> {
        let mark = self.mark(marker);
        match event {
            Event::Scalar(text, style, anchor, _tag) => {
                self.count(1, &mark)?;
                let value = resolve_scalar(text, style);
                self.push(Node::new(value, mark), anchor)?;
            }
            Event::SequenceStart(anchor, _) => {
                self.count(1, &mark)?;
                self.stack.push(Open::Seq(vec![], mark, anchor))
            }
            Event::MappingStart(anchor, _) => {
                self.count(1, &mark)?;
                self.stack.push(Open::Map(vec![], None, mark, anchor))
            }
            Event::SequenceEnd | Event::MappingEnd => {
                let (node, anchor) = match self.stack.pop() {
                    Some(Open::Seq(items, mark, anchor)) => {
                        (Node::new(Value::Seq(items), mark), anchor)
                    }
                    Some(Open::Map(items, _, mark, anchor)) => {
                        // yaml-rust2 marks a block map's start after its first key: a map
                        // starts where its first key does.
                        let mark = items.first().map_or(mark, |(k, _)| k.mark.clone());
                        (Node::new(Value::Map(items), mark), anchor)
                    }
                    None => {
                        return Err(SyntaxError {
                            mark,
                            message: "unbalanced YAML".into(),
                        })
                    }
                };
                self.push(node, anchor)?;
            }
            Event::Alias(id) => {
                let Some(k) = self.anchors.iter().rposition(|(a, ..)| *a == id) else {
                    return Err(SyntaxError {
                        mark,
                        message: "alias to an unknown anchor".into(),
                    });
                };
                // Counted before the copy is made, so a bomb stops before it allocates.
                self.count(self.anchors[k].2, &mark)?;
                // The alias takes the anchored value but is reported where it is used.
                let node = Node::new(self.anchors[k].1.value.clone(), mark);
                self.push(node, 0)?;
            }
            Event::StreamStart | Event::DocumentStart | Event::DocumentEnd | Event::Nothing => {}
            Event::StreamEnd => {}
        }
        Ok(())
    }

    /// Counts `n` more nodes against [`MAX_NODES`].
    fn count(&mut self, n: usize, mark: &Mark) -> Result<(), SyntaxError> {
        self.nodes = self.nodes.saturating_add(n);
        if self.nodes > MAX_NODES {
            return Err(SyntaxError {
                mark: mark.clone(),
                message: format!(
                    "the document expands to more than {MAX_NODES} values (aliases counted at each use): \
                     an alias bomb, or a pipeline far larger than any real one; write the values out"
                ),
            });
        }
        Ok(())
    }

    fn push(&mut self, node: Node, anchor: usize) -> Result<(), SyntaxError> {
        if anchor > 0 {
            self.anchors.push((anchor, node.clone(), node_count(&node)));
        }
        match self.stack.last_mut() {
            None => self.root = Some(node),
            Some(Open::Seq(items, ..)) => items.push(node),
            Some(Open::Map(items, key, ..)) => match key.take() {
                None => {
                    if matches!(node.value, Value::Seq(_) | Value::Map(_)) {
                        return Err(SyntaxError {
                            mark: node.mark,
                            message: "a map key must be a plain value, not a list or map".into(),
                        });
                    }
                    *key = Some(node);
                }
                Some(k) => items.push((k, node)),
            },
        }
        Ok(())
    }
}

/// How many nodes `node` holds (itself included).
fn node_count(node: &Node) -> usize {
    match &node.value {
        Value::Seq(items) => 1 + items.iter().map(node_count).sum::<usize>(),
        Value::Map(items) => {
            1 + items
                .iter()
                .map(|(k, v)| node_count(k) + node_count(v))
                .sum::<usize>()
        }
        _ => 1,
    }
}

/// YAML 1.2 core schema resolution of a scalar.
fn resolve_scalar(text: String, style: TScalarStyle) -> Value {
    if style != TScalarStyle::Plain {
        return Value::Str { text, plain: false };
    }
    match text.as_str() {
        "" | "~" | "null" | "Null" | "NULL" => return Value::Null,
        "true" | "True" | "TRUE" => return Value::Bool(true),
        "false" | "False" | "FALSE" => return Value::Bool(false),
        ".inf" | ".Inf" | ".INF" | "+.inf" | "+.Inf" | "+.INF" => {
            return Value::Float(f64::INFINITY)
        }
        "-.inf" | "-.Inf" | "-.INF" => return Value::Float(f64::NEG_INFINITY),
        ".nan" | ".NaN" | ".NAN" => return Value::Float(f64::NAN),
        _ => {}
    }
    if let Some(v) = parse_int(&text) {
        return Value::Int(v);
    }
    let looks_numeric = text
        .trim_start_matches(['-', '+'])
        .starts_with(|c: char| c.is_ascii_digit() || c == '.');
    if looks_numeric
        && text
            .chars()
            .all(|c| c.is_ascii_digit() || "+-.eE".contains(c))
    {
        if let Ok(v) = text.parse::<f64>() {
            return Value::Float(v);
        }
    }
    Value::Str { text, plain: true }
}

fn parse_int(text: &str) -> Option<i64> {
    let (neg, digits) = match text.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, text.strip_prefix('+').unwrap_or(text)),
    };
    let (radix, digits) = if let Some(h) = digits.strip_prefix("0x") {
        (16, h)
    } else if let Some(o) = digits.strip_prefix("0o") {
        (8, o)
    } else {
        (10, digits)
    };
    if digits.is_empty() || !digits.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    let v = i64::from_str_radix(digits, radix).ok()?;
    Some(if neg { -v } else { v })
}

// ---------------------------------------------------------------------------------------
// serde

/// A deserialization error with the position of the node that caused it.
#[derive(Clone, Debug)]
pub struct DeError {
    pub message: String,
    pub mark: Option<Mark>,
    /// What to do about it: for an unknown field, the nearest accepted one.
    pub help: Option<String>,
}

impl DeError {
    fn at(mut self, mark: &Mark) -> Self {
        if self.mark.is_none() {
            self.mark = Some(mark.clone());
        }
        self
    }
}

impl fmt::Display for DeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for DeError {}

impl de::Error for DeError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        DeError {
            message: msg.to_string(),
            mark: None,
            help: None,
        }
    }

    /// serde's message (which lists the accepted fields) plus the nearest one: a typo is
    /// the usual cause, and the list alone makes the user spot the difference.
    fn unknown_field(field: &str, expected: &'static [&'static str]) -> Self {
        let mut e = <Self as de::Error>::custom(format_args!(
            "unknown field `{field}`, {}",
            match expected {
                [] => "there are no fields".to_string(),
                _ => format!(
                    "expected one of {}",
                    expected
                        .iter()
                        .map(|f| format!("`{f}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }
        ));
        e.help = crate::config::did_you_mean(field, expected.iter().copied());
        e
    }
}

/// Deserializes a `T` from a node; errors carry the innermost node's position.
pub fn from_node<T: de::DeserializeOwned>(node: &Node) -> Result<T, DeError> {
    T::deserialize(node).map_err(|e| e.at(&node.mark))
}

impl<'de> de::Deserializer<'de> for &Node {
    type Error = DeError;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        match &self.value {
            Value::Null => visitor.visit_unit(),
            Value::Bool(b) => visitor.visit_bool(*b),
            Value::Int(i) => visitor.visit_i64(*i),
            Value::Float(x) => visitor.visit_f64(*x),
            Value::Str { text, .. } => visitor.visit_str(text),
            Value::Seq(items) => visitor.visit_seq(SeqAccess {
                items: items.iter(),
            }),
            Value::Map(items) => visitor.visit_map(MapAccess {
                items: items.iter(),
                value: None,
            }),
        }
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        match self.value {
            Value::Null => visitor.visit_none(),
            _ => visitor.visit_some(self),
        }
    }

    // A string option given a plain `123`, `true` or `1.5` gets its text, as in serde_yaml.
    fn deserialize_str<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        match &self.value {
            Value::Bool(_) | Value::Int(_) | Value::Float(_) => {
                visitor.visit_string(self.scalar_text().unwrap_or_default())
            }
            _ => self.deserialize_any(visitor),
        }
    }

    fn deserialize_string<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        self.deserialize_str(visitor)
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value, DeError> {
        visitor.visit_newtype_struct(self)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, DeError> {
        match &self.value {
            Value::Str { text, .. } => visitor.visit_enum(text.as_str().into_deserializer()),
            Value::Map(items) if items.len() == 1 => visitor.visit_enum(EnumAccess {
                key: &items[0].0,
                value: &items[0].1,
            }),
            _ => Err(de::Error::custom(format!(
                "expected a variant name or a map with one key, found {}",
                self.kind()
            ))),
        }
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char bytes byte_buf unit
        unit_struct seq tuple tuple_struct map struct identifier ignored_any
    }
}

struct SeqAccess<'a> {
    items: std::slice::Iter<'a, Node>,
}

impl<'de> de::SeqAccess<'de> for SeqAccess<'_> {
    type Error = DeError;
    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, DeError> {
        match self.items.next() {
            Some(node) => seed
                .deserialize(node)
                .map(Some)
                .map_err(|e| e.at(&node.mark)),
            None => Ok(None),
        }
    }
    fn size_hint(&self) -> Option<usize> {
        Some(self.items.len())
    }
}

struct MapAccess<'a> {
    items: std::slice::Iter<'a, (Node, Node)>,
    value: Option<&'a Node>,
}

impl<'de> de::MapAccess<'de> for MapAccess<'_> {
    type Error = DeError;
    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, DeError> {
        match self.items.next() {
            Some((key, value)) => {
                self.value = Some(value);
                // An unknown field is reported here, at the key.
                seed.deserialize(key).map(Some).map_err(|e| e.at(&key.mark))
            }
            None => Ok(None),
        }
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, DeError> {
        let value = self
            .value
            .take()
            .ok_or_else(|| de::Error::custom("value without a key"))?;
        seed.deserialize(value).map_err(|e| e.at(&value.mark))
    }
    fn size_hint(&self) -> Option<usize> {
        Some(self.items.len())
    }
}

struct EnumAccess<'a> {
    key: &'a Node,
    value: &'a Node,
}

impl<'de, 'a> de::EnumAccess<'de> for EnumAccess<'a> {
    type Error = DeError;
    type Variant = &'a Node;
    fn variant_seed<V: DeserializeSeed<'de>>(
        self,
        seed: V,
    ) -> Result<(V::Value, &'a Node), DeError> {
        let v = seed
            .deserialize(self.key)
            .map_err(|e| e.at(&self.key.mark))?;
        Ok((v, self.value))
    }
}

impl<'de> de::VariantAccess<'de> for &Node {
    type Error = DeError;
    fn unit_variant(self) -> Result<(), DeError> {
        match self.value {
            Value::Null => Ok(()),
            _ => Err(de::Error::custom(format!(
                "expected no value, found {}",
                self.kind()
            ))),
        }
    }
    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, seed: T) -> Result<T::Value, DeError> {
        seed.deserialize(self).map_err(|e| e.at(&self.mark))
    }
    fn tuple_variant<V: Visitor<'de>>(self, _len: usize, visitor: V) -> Result<V::Value, DeError> {
        de::Deserializer::deserialize_seq(self, visitor).map_err(|e| e.at(&self.mark))
    }
    fn struct_variant<V: Visitor<'de>>(
        self,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, DeError> {
        de::Deserializer::deserialize_map(self, visitor).map_err(|e| e.at(&self.mark))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    fn p(text: &str) -> Node {
        parse(text, &Arc::from("t.yaml")).unwrap()
    }

    #[test]
    fn marks_are_one_based_line_and_column() {
        let n = p("a: 1\nbb:\n  - x\n  - {c: 2.5}\n");
        let bb = n.get("bb").unwrap();
        let Value::Seq(items) = &bb.value else {
            panic!("not a list")
        };
        assert_eq!((items[0].mark.line, items[0].mark.col), (3, 5));
        assert_eq!((bb.mark.line, bb.mark.col), (3, 3));
        assert_eq!((n.mark.line, n.mark.col), (1, 1));
        let c = items[1].get("c").unwrap();
        assert!(matches!(c.value, Value::Float(v) if v == 2.5));
        assert_eq!((c.mark.line, c.mark.col), (4, 9));
        let a = n.get("a").unwrap();
        assert_eq!((a.mark.line, a.mark.col), (1, 4));
    }

    #[test]
    fn core_schema_scalars() {
        let n = p("a: ~\nb: true\nc: -12\nd: 0x1f\ne: 1e3\nf: '12'\ng: 1.2.3\nh: .inf\n");
        assert!(matches!(n.get("a").unwrap().value, Value::Null));
        assert!(matches!(n.get("b").unwrap().value, Value::Bool(true)));
        assert!(matches!(n.get("c").unwrap().value, Value::Int(-12)));
        assert!(matches!(n.get("d").unwrap().value, Value::Int(31)));
        assert!(matches!(n.get("e").unwrap().value, Value::Float(v) if v == 1000.0));
        assert_eq!(n.get("f").unwrap().as_str(), Some("12"));
        assert_eq!(n.get("g").unwrap().as_str(), Some("1.2.3"));
        assert!(matches!(n.get("h").unwrap().value, Value::Float(v) if v.is_infinite()));
    }

    #[test]
    fn syntax_error_has_position() {
        let e = parse("a: [1, 2\nb: 3\n", &Arc::from("t.yaml")).unwrap_err();
        assert_eq!(e.mark.file.as_ref(), "t.yaml");
        assert!(e.mark.line >= 1);
    }

    #[derive(Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Opts {
        k: usize,
        #[serde(default)]
        name: String,
        #[serde(default)]
        list: Vec<f64>,
        mode: Option<Mode>,
    }

    #[derive(Deserialize, Debug, PartialEq)]
    #[serde(rename_all = "snake_case")]
    enum Mode {
        Fast,
        Exact,
    }

    #[test]
    fn deserialize_errors_point_at_the_culprit() {
        let ok: Opts = from_node(&p("k: 3\nname: 12\nlist: [1, 2.5]\nmode: exact\n")).unwrap();
        assert_eq!(ok.k, 3);
        assert_eq!(ok.name, "12");
        assert_eq!(ok.list, vec![1.0, 2.5]);
        assert_eq!(ok.mode, Some(Mode::Exact));

        let unknown = from_node::<Opts>(&p("k: 3\nkk: 4\n")).unwrap_err();
        assert!(
            unknown.message.contains("unknown field `kk`"),
            "{}",
            unknown.message
        );
        assert_eq!(unknown.mark.as_ref().map(|m| (m.line, m.col)), Some((2, 1)));

        let wrong = from_node::<Opts>(&p("k: 3\nlist: [1, x]\n")).unwrap_err();
        assert!(wrong.message.contains("invalid type"), "{}", wrong.message);
        assert_eq!(wrong.mark.as_ref().map(|m| (m.line, m.col)), Some((2, 11)));

        let missing = from_node::<Opts>(&p("name: a\n")).unwrap_err();
        assert!(
            missing.message.contains("missing field `k`"),
            "{}",
            missing.message
        );
        assert_eq!(missing.mark.as_ref().map(|m| (m.line, m.col)), Some((1, 1)));

        let variant = from_node::<Opts>(&p("k: 1\nmode: slow\n")).unwrap_err();
        assert!(
            variant.message.contains("unknown variant `slow`"),
            "{}",
            variant.message
        );
        assert_eq!(variant.mark.as_ref().map(|m| (m.line, m.col)), Some((2, 7)));
    }
}
