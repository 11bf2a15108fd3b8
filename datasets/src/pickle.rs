//! A reader for the Python pickles of the Planetoid data sets (protocol 2, as Python 2's
//! `cPickle` wrote them): the opcodes those files use, evaluated into a [`Value`] tree with
//! shared mutable objects, as the pickle machine's memo requires (an object stored in the
//! memo and then filled by `APPENDS`, `SETITEMS` or `BUILD` is the same object when fetched
//! again). Classes are not imported, only named: [`Value::Object`] keeps the class, the
//! constructor arguments and the state, and the callers interpret numpy arrays, scipy sparse
//! matrices and dicts from that. Any other opcode is an error, never a guess.

use std::cell::RefCell;
use std::rc::Rc;

/// A shared, mutable pickle value.
pub type Obj = Rc<RefCell<Value>>;

/// A value of the pickle machine.
#[derive(Debug, Clone)]
pub enum Value {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer.
    Int(i64),
    /// A Python 2 `str` (bytes).
    Bytes(Vec<u8>),
    /// A tuple.
    Tuple(Vec<Obj>),
    /// A list.
    List(Vec<Obj>),
    /// A dict, in insertion order.
    Dict(Vec<(Obj, Obj)>),
    /// A global name, `module.name`.
    Global(String),
    /// An object made by calling `class` with `args` (REDUCE or NEWOBJ), then given `state`
    /// (BUILD) and `items` (SETITEMS, as for a defaultdict).
    Object {
        /// The class or callable, a [`Value::Global`].
        class: Obj,
        /// The arguments, a tuple.
        args: Obj,
        /// The state given by BUILD.
        state: Option<Obj>,
        /// Items set by SETITEMS.
        items: Vec<(Obj, Obj)>,
    },
}

impl Value {
    /// Moves the children out (Object's class and args become `None`).
    fn take_children(&mut self) -> Vec<Obj> {
        match self {
            Value::Tuple(v) | Value::List(v) => std::mem::take(v),
            Value::Dict(d) => std::mem::take(d)
                .into_iter()
                .flat_map(|(k, v)| [k, v])
                .collect(),
            Value::Object {
                class,
                args,
                state,
                items,
            } => {
                let mut out = vec![
                    std::mem::replace(class, obj(Value::None)),
                    std::mem::replace(args, obj(Value::None)),
                ];
                out.extend(state.take());
                out.extend(std::mem::take(items).into_iter().flat_map(|(k, v)| [k, v]));
                out
            }
            _ => Vec::new(),
        }
    }
}

impl Drop for Value {
    /// Iterative: a value nested a million deep (a hostile file) is freed without recursing
    /// once per level, which would overflow the stack.
    fn drop(&mut self) {
        let mut pending = self.take_children();
        while let Some(o) = pending.pop() {
            if let Ok(cell) = Rc::try_unwrap(o) {
                let mut v = cell.into_inner();
                pending.extend(v.take_children());
            }
        }
    }
}

fn obj(v: Value) -> Obj {
    Rc::new(RefCell::new(v))
}

impl Value {
    /// The global name of an object's class (or of a global), if any.
    pub fn class_name(&self) -> Option<String> {
        match self {
            Value::Global(g) => Some(g.clone()),
            Value::Object { class, .. } => class.borrow().class_name(),
            _ => None,
        }
    }
}

/// Evaluates a pickle; `Err` names the byte offset and what is wrong.
pub fn load(data: &[u8]) -> Result<Obj, String> {
    let mut stack: Vec<Obj> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: std::collections::HashMap<u32, Obj> = Default::default();
    let mut pos = 0usize;
    let take = |pos: &mut usize, n: usize| -> Result<&[u8], String> {
        let end = pos
            .checked_add(n)
            .filter(|&e| e <= data.len())
            .ok_or_else(|| format!("offset {pos}: truncated ({n} bytes needed)"))?;
        let s = &data[*pos..end];
        *pos = end;
        Ok(s)
    };
    let u32le = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    loop {
        let at = pos;
        let op = take(&mut pos, 1)?[0];
        let pop = |stack: &mut Vec<Obj>| {
            stack
                .pop()
                .ok_or_else(|| format!("offset {at}: empty stack"))
        };
        let since_mark =
            |stack: &mut Vec<Obj>, marks: &mut Vec<usize>| -> Result<Vec<Obj>, String> {
                let m = marks.pop().ok_or_else(|| format!("offset {at}: no MARK"))?;
                if m > stack.len() {
                    return Err(format!("offset {at}: MARK above the stack"));
                }
                Ok(stack.split_off(m))
            };
        match op {
            0x80 => {
                // PROTO
                let v = take(&mut pos, 1)?[0];
                if v > 2 {
                    return Err(format!(
                        "offset {at}: pickle protocol {v} (only 2 and below are read)"
                    ));
                }
            }
            b'.' => return pop(&mut stack),
            b'c' => {
                // GLOBAL: "module\nname\n"
                let mut line = || -> Result<String, String> {
                    let rest = &data[pos..];
                    let n = rest
                        .iter()
                        .position(|&b| b == b'\n')
                        .ok_or_else(|| format!("offset {at}: GLOBAL without a newline"))?;
                    let s = String::from_utf8_lossy(&rest[..n]).to_string();
                    pos += n + 1;
                    Ok(s)
                };
                let (m, n) = (line()?, line()?);
                stack.push(obj(Value::Global(format!("{m}.{n}"))));
            }
            b'q' => {
                let i = take(&mut pos, 1)?[0] as u32;
                memo.insert(
                    i,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| format!("offset {at}: BINPUT on an empty stack"))?,
                );
            }
            b'r' => {
                let i = u32le(take(&mut pos, 4)?);
                memo.insert(
                    i,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| format!("offset {at}: LONG_BINPUT on an empty stack"))?,
                );
            }
            b'h' | b'j' => {
                let i = if op == b'h' {
                    take(&mut pos, 1)?[0] as u32
                } else {
                    u32le(take(&mut pos, 4)?)
                };
                let v = memo
                    .get(&i)
                    .cloned()
                    .ok_or_else(|| format!("offset {at}: memo {i} is empty"))?;
                stack.push(v);
            }
            b'J' => stack.push(obj(Value::Int(i32::from_le_bytes(
                take(&mut pos, 4)?.try_into().unwrap_or([0; 4]),
            ) as i64))),
            b'K' => stack.push(obj(Value::Int(take(&mut pos, 1)?[0] as i64))),
            b'M' => {
                let b = take(&mut pos, 2)?;
                stack.push(obj(Value::Int(u16::from_le_bytes([b[0], b[1]]) as i64)));
            }
            b'U' => {
                let n = take(&mut pos, 1)?[0] as usize;
                stack.push(obj(Value::Bytes(take(&mut pos, n)?.to_vec())));
            }
            b'T' => {
                let n = u32le(take(&mut pos, 4)?) as usize;
                stack.push(obj(Value::Bytes(take(&mut pos, n)?.to_vec())));
            }
            b'N' => stack.push(obj(Value::None)),
            0x88 => stack.push(obj(Value::Bool(true))),
            0x89 => stack.push(obj(Value::Bool(false))),
            b'(' => marks.push(stack.len()),
            b't' => {
                let items = since_mark(&mut stack, &mut marks)?;
                stack.push(obj(Value::Tuple(items)));
            }
            b')' => stack.push(obj(Value::Tuple(Vec::new()))),
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(format!(
                        "offset {at}: TUPLE{n} on a stack of {}",
                        stack.len()
                    ));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(obj(Value::Tuple(items)));
            }
            b']' => stack.push(obj(Value::List(Vec::new()))),
            b'}' => stack.push(obj(Value::Dict(Vec::new()))),
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop(&mut stack)?]
                } else {
                    since_mark(&mut stack, &mut marks)?
                };
                let top = stack
                    .last()
                    .ok_or_else(|| format!("offset {at}: APPEND to nothing"))?;
                match &mut *top.borrow_mut() {
                    Value::List(l) => l.extend(items),
                    _ => return Err(format!("offset {at}: APPEND to a non-list")),
                }
            }
            b'u' => {
                let items = since_mark(&mut stack, &mut marks)?;
                if items.len() % 2 != 0 {
                    return Err(format!("offset {at}: SETITEMS with an odd count"));
                }
                let pairs: Vec<(Obj, Obj)> = items
                    .chunks(2)
                    .map(|p| (p[0].clone(), p[1].clone()))
                    .collect();
                let top = stack
                    .last()
                    .ok_or_else(|| format!("offset {at}: SETITEMS on nothing"))?;
                match &mut *top.borrow_mut() {
                    Value::Dict(d) => d.extend(pairs),
                    Value::Object { items, .. } => items.extend(pairs),
                    _ => return Err(format!("offset {at}: SETITEMS on a non-dict")),
                }
            }
            b'R' | 0x81 => {
                // REDUCE (callable, args) / NEWOBJ (cls, args)
                let args = pop(&mut stack)?;
                let class = pop(&mut stack)?;
                stack.push(obj(Value::Object {
                    class,
                    args,
                    state: None,
                    items: Vec::new(),
                }));
            }
            b'b' => {
                let state = pop(&mut stack)?;
                let top = stack
                    .last()
                    .ok_or_else(|| format!("offset {at}: BUILD on nothing"))?;
                match &mut *top.borrow_mut() {
                    Value::Object { state: s, .. } => *s = Some(state),
                    _ => return Err(format!("offset {at}: BUILD on a non-object")),
                }
            }
            other => return Err(format!("offset {at}: opcode 0x{other:02x} is not read")),
        }
    }
}
