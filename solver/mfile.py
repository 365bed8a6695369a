"""A safe evaluator of the subset of MATLAB that MATPOWER case files are written in.

MATPOWER's ``loadcase`` runs a case file as MATLAB code. Most files only assign matrices,
but the distribution feeders convert units after the matrices (``Vbase = mpc.bus(1,
BASE_KV) * 1e3;``, ``mpc.bus(:, [PD, QD]) = mpc.bus(:, [PD, QD]) / 1e3;``) and some cells
hold arithmetic (``135/sqrt(3)``). This module parses a file into a small syntax tree and
evaluates it; nothing in the file is ever run as code. What it understands:

- ``function OUT = NAME`` (the case struct is the variable OUT; a script has ``mpc``);
- assignments to variables, struct fields (``mpc.bus``) and indexed fields
  (``mpc.branch(:, [BR_R BR_X]) = ...``, ``mpc.gen(k, PMIN) = ...``), growing as MATLAB does;
- ``[A, B, ...] = idx_bus;`` (also ``idx_brch``, ``idx_gen``, ``idx_cost``) and
  ``define_constants;``, which bind MATPOWER's named column constants;
- ``if / elseif / else / end`` (the branch not taken is parsed, not run);
- numbers (``Inf``, ``NaN``, ``pi``, ``eps``, ``true``, ``false``), strings, matrices
  ``[...]`` (rows by ``;`` or a new line, ``...`` continues a line), cell arrays ``{...}``;
- ``+ - * / \\ ^ .* ./ .\\ .^ ' .'`` (of two matrices, ``*`` is the matrix product and
  ``/``, ``\\``, ``^`` are not understood), comparisons, ``& | ~ && ||``, ranges ``a:b``,
  ``a:s:b``, indexing with ``:``, ``end``, numbers and logical masks;
- the functions ``sqrt exp log log10 abs sin cos tan asin acos atan floor ceil round fix
  isinf isnan find any all zeros ones size numel length``.

Anything else (another statement, function, operator, or a complex result) raises
:class:`MFileError` with the file, the line and what was not understood: a file is never
read with a statement skipped.
"""

from __future__ import annotations

import itertools
import math
import operator
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from solver.network import CaseError


class MFileError(CaseError):
    """A MATLAB text outside the subset, or wrong within it: names the file and line."""


# ----------------------------------------------------------------------------- constants

# MATPOWER's idx_* functions: their outputs in order and the column each names
# (lib/idx_bus.m, idx_brch.m, idx_gen.m, idx_cost.m of MATPOWER 8.1; a test compares).
IDX_FUNCTIONS: dict[str, tuple[tuple[str, int], ...]] = {
    "idx_bus": (
        ("PQ", 1), ("PV", 2), ("REF", 3), ("NONE", 4), ("BUS_I", 1), ("BUS_TYPE", 2),
        ("PD", 3), ("QD", 4), ("GS", 5), ("BS", 6), ("BUS_AREA", 7), ("VM", 8), ("VA", 9),
        ("BASE_KV", 10), ("ZONE", 11), ("VMAX", 12), ("VMIN", 13), ("LAM_P", 14),
        ("LAM_Q", 15), ("MU_VMAX", 16), ("MU_VMIN", 17),
    ),
    "idx_brch": (
        ("F_BUS", 1), ("T_BUS", 2), ("BR_R", 3), ("BR_X", 4), ("BR_B", 5), ("RATE_A", 6),
        ("RATE_B", 7), ("RATE_C", 8), ("TAP", 9), ("SHIFT", 10), ("BR_STATUS", 11),
        ("PF", 14), ("QF", 15), ("PT", 16), ("QT", 17), ("MU_SF", 18), ("MU_ST", 19),
        ("ANGMIN", 12), ("ANGMAX", 13), ("MU_ANGMIN", 20), ("MU_ANGMAX", 21),
    ),
    "idx_gen": (
        ("GEN_BUS", 1), ("PG", 2), ("QG", 3), ("QMAX", 4), ("QMIN", 5), ("VG", 6),
        ("MBASE", 7), ("GEN_STATUS", 8), ("PMAX", 9), ("PMIN", 10), ("MU_PMAX", 22),
        ("MU_PMIN", 23), ("MU_QMAX", 24), ("MU_QMIN", 25), ("PC1", 11), ("PC2", 12),
        ("QC1MIN", 13), ("QC1MAX", 14), ("QC2MIN", 15), ("QC2MAX", 16), ("RAMP_AGC", 17),
        ("RAMP_10", 18), ("RAMP_30", 19), ("RAMP_Q", 20), ("APF", 21),
    ),
    "idx_cost": (
        ("PW_LINEAR", 1), ("POLYNOMIAL", 2), ("MODEL", 1), ("STARTUP", 2), ("SHUTDOWN", 3),
        ("NCOST", 4), ("COST", 5),
    ),
}
_CONSTANTS: dict[str, float] = {
    "Inf": math.inf, "inf": math.inf, "NaN": math.nan, "nan": math.nan, "pi": math.pi,
    "eps": float(np.finfo(float).eps), "true": 1.0, "false": 0.0,
}

# ----------------------------------------------------------------------------- tokens

_NUM = r"(?:\d+\.?\d*|\.\d+)(?:[eEdD][-+]?\d+)?"
_TOKEN = re.compile(
    rf"(?P<num>{_NUM})(?P<bad>[A-Za-z_]\w*)?"
    r"|(?P<name>[A-Za-z_]\w*)"
    r"|(?P<op>\.\.\.|\.\*|\./|\.\\|\.\^|\.'|==|~=|!=|<=|>=|&&|\|\||[-+*/\\^<>=&|~!:,;()\[\]{}.'\"@])"
    r"|(?P<nl>\r?\n)"
    r"|(?P<ws>[ \t\f\v]+)"
    r"|(?P<comment>[%#][^\n]*)"
)
_FAST_NUM = rf"[-+]?(?:{_NUM}|Inf|inf|NaN|nan)"
# A matrix row of plain numbers (the bulk of every case file), read without the parser.
_FAST_ROW = re.compile(
    rf"[ \t]*((?:{_FAST_NUM}[ \t,]+)*{_FAST_NUM})[ \t,]*"
    r"(?:;[ \t]*(?:[%#][^\n]*)?(?:\r?\n)?|(?:[%#][^\n]*)?\r?\n|(?=\]))"
)
_SPLIT = re.compile(r"[ \t,]+")
_KEYWORDS = {"if", "elseif", "else", "end", "for", "while", "switch", "case", "otherwise",
             "function", "return", "break", "continue", "try", "catch", "global", "persistent"}
_VALUE_END = {"num", "name", "str", ")", "]", "}", "'", ".'", "end"}


@dataclass
class Tok:
    kind: str  # num name str op nl eof
    text: str
    line: int
    space_before: bool
    value: Any = None


class Lexer:
    """Tokens on demand: the parser's context decides how ``'``, blanks and rows read."""

    def __init__(self, text: str, where: str) -> None:
        self.text, self.where = text, where
        self.pos, self.line = 0, 1
        self.prev_kind = ""  # kind/text of the last token, to tell transpose from a string
        self._peeked: Tok | None = None

    def error(self, line: int, msg: str) -> MFileError:
        return MFileError(f"{self.where}:{line}: {msg}")

    def peek(self) -> Tok:
        if self._peeked is None:
            self._peeked = self._next()
        return self._peeked

    def take(self) -> Tok:
        tok = self.peek()
        self._peeked = None
        return tok

    def _next(self) -> Tok:
        """The next token; blanks, comments and continuations before it set its
        ``space_before``."""
        space = False
        text = self.text
        while True:
            if self.pos >= len(text):
                return Tok("eof", "", self.line, space)
            if text.startswith("%{", self.pos) and self._line_is(self.pos, "%{"):
                self._block_comment()
                continue
            m = _TOKEN.match(text, self.pos)
            if m is None:
                raise self.error(self.line, f"cannot read {text[self.pos]!r}")
            kind = m.lastgroup
            self.pos = m.end()
            if kind in ("ws", "comment"):
                space = True
                continue
            if m.group(0) == "...":  # continuation: the rest of the line is a comment
                self._skip_line()
                space = True
                continue
            if kind in ("num", "bad"):
                return self._number(m, space)
            if kind == "nl":
                return self._newline(space)
            if kind == "name":
                return self._name(m.group(0), space)
            return self._operator(m.group(0), space)

    def _skip_line(self) -> None:
        nl = self.text.find("\n", self.pos)
        self.pos = len(self.text) if nl < 0 else nl + 1
        self.line += 1

    def _number(self, m: re.Match[str], space: bool) -> Tok:
        if m.group("bad"):
            raise self.error(self.line, f"not a number: {m.group(0)!r}")
        value = float(m.group("num").replace("d", "e").replace("D", "e"))
        self.prev_kind = "num"
        return Tok("num", m.group("num"), self.line, space, value)

    def _newline(self, space: bool) -> Tok:
        tok = Tok("nl", "\n", self.line, space)
        self.line += 1
        self.prev_kind = "nl"
        return tok

    def _name(self, name: str, space: bool) -> Tok:
        self.prev_kind = "end" if name == "end" else "name"
        return Tok("name", name, self.line, space)

    def _operator(self, op: str, space: bool) -> Tok:
        """An operator, or a string: a quote that cannot be a transpose opens one."""
        if op in ("'", '"') and (op == '"' or space or self.prev_kind not in _VALUE_END):
            return self._string(op, space)
        self.prev_kind = op
        return Tok("op", op, self.line, space)

    def _line_is(self, pos: int, what: str) -> bool:
        start = self.text.rfind("\n", 0, pos) + 1
        end = self.text.find("\n", pos)
        return self.text[start : len(self.text) if end < 0 else end].strip() == what

    def _block_comment(self) -> None:
        depth, line = 0, self.line
        for raw in self.text[self.pos :].splitlines(keepends=True):
            self.pos += len(raw)
            stripped = raw.strip()
            if stripped == "%{":
                depth += 1
            elif stripped == "%}":
                depth -= 1
            if raw.endswith("\n"):
                self.line += 1
            if depth == 0:
                return
        raise self.error(line, "block comment '%{' is not closed with '%}'")

    def _string(self, quote: str, space: bool) -> Tok:
        out, line, text = [], self.line, self.text
        while True:
            if self.pos >= len(text) or text[self.pos] == "\n":
                raise self.error(line, "string is not closed")
            ch = text[self.pos]
            self.pos += 1
            if ch == quote:
                if text.startswith(quote, self.pos):
                    out.append(quote)
                    self.pos += 1
                    continue
                self.prev_kind = "str"
                return Tok("str", "".join(out), line, space, "".join(out))
            out.append(ch)

    def fast_row(self) -> list[float] | None:
        """A whole matrix row of plain numbers at the cursor, or None (the parser reads it)."""
        if self._peeked is not None:
            return None
        m = _FAST_ROW.match(self.text, self.pos)
        if m is None:
            return None
        values = [float(v.replace("d", "e").replace("D", "e")) for v in _SPLIT.split(m.group(1))]
        self.pos = m.end()
        if self.text[m.end() - 1 : m.end()] == "\n":
            self.line += 1
        self.prev_kind = ";"
        return values


# ----------------------------------------------------------------------------- syntax tree


@dataclass
class Node:
    line: int


@dataclass
class Num(Node):
    value: float


@dataclass
class Str(Node):
    value: str


@dataclass
class Name(Node):
    name: str


@dataclass
class Colon(Node):
    """A bare ``:`` in an index."""


@dataclass
class End(Node):
    """``end`` inside an index: the size of that dimension."""


@dataclass
class Field(Node):
    base: Node
    name: str


@dataclass
class Index(Node):
    """``base(args)``: a function call or an index, decided when evaluated."""

    base: Node
    args: list[Node]


@dataclass
class Binary(Node):
    op: str
    left: Node
    right: Node


@dataclass
class Unary(Node):
    op: str
    operand: Node


@dataclass
class Postfix(Node):
    op: str  # ' or .'
    operand: Node


@dataclass
class Range(Node):
    start: Node
    step: Node | None
    stop: Node


@dataclass
class Row:
    line: int
    elems: list[Node] | None = None  # parsed elements
    values: list[float] | None = None  # a fast row of plain numbers


@dataclass
class Matrix(Node):
    rows: list[Row]
    cell: bool = False


@dataclass
class Assign(Node):
    target: Node  # Name, Field or Index
    value: Node


@dataclass
class MultiAssign(Node):
    names: list[str]
    function: str


@dataclass
class Command(Node):
    name: str


@dataclass
class If(Node):
    branches: list[tuple[Node, list[Node]]]  # (condition, body); else has condition None
    orelse: list[Node] = field(default_factory=list)


@dataclass
class Program:
    output: str
    function: str | None
    body: list[Node]


# ----------------------------------------------------------------------------- parser

_BINARY_LEVELS: list[set[str]] = [
    {"||"}, {"&&"}, {"|"}, {"&"}, {"<", "<=", ">", ">=", "==", "~=", "!="},
]
_ADD, _MUL = {"+", "-"}, {"*", "/", ".*", "./", "\\", ".\\"}


class Parser:
    """The syntax tree of a text, by recursive descent over the Lexer's tokens."""

    def __init__(self, text: str, where: str, fast: bool = True) -> None:
        self.lex = Lexer(text, where)
        self.where = where
        self.fast = fast
        self.depth = 0  # bracket nesting: inside [] or {} blanks separate elements
        self.paren = 0
        self.in_index = 0
        self.assigning = ""  # the target being assigned, for messages ("mpc.gencost: ")

    def error(self, tok: Tok, msg: str) -> MFileError:
        return self.lex.error(tok.line, msg)

    def _expect(self, text: str) -> Tok:
        tok = self.lex.take()
        if tok.text != text or tok.kind not in ("op", "name"):
            raise self.error(tok, f"expected {text!r}, found {_describe(tok)}")
        return tok

    def _skip_newlines(self) -> None:
        while True:
            tok = self.lex.peek()
            if tok.kind == "nl" or (tok.kind == "op" and tok.text in (";", ",")):
                self.lex.take()
            else:
                return

    # -------------------------------------------------------------- statements

    def program(self) -> Program:
        self._skip_newlines()
        output, function = "mpc", None
        tok = self.lex.peek()
        if tok.kind == "name" and tok.text == "function":
            self.lex.take()
            names = self._function_header()
            output, function = names
        body = self._block(top=True)
        return Program(output=output, function=function, body=body)

    def _function_header(self) -> tuple[str, str]:
        first = self.lex.take()
        if first.kind != "name":
            raise self.error(first, "expected 'function OUT = NAME'")
        if self.lex.peek().text == "=":
            self.lex.take()
            name = self.lex.take()
            if name.kind != "name":
                raise self.error(name, "expected the function's name after '='")
            output, fname = first.text, name.text
        else:
            raise self.error(first, "a case file's function must return the case: "
                                    "'function mpc = NAME'")
        if self.lex.peek().text == "(":
            self.lex.take()
            if self.lex.take().text != ")":
                raise self.error(name, "a case function takes no arguments")
        self._end_statement()
        return output, fname

    def _block(self, top: bool = False, stops: tuple[str, ...] = ()) -> list[Node]:
        body: list[Node] = []
        while True:
            self._skip_newlines()
            tok = self.lex.peek()
            if tok.kind == "eof":
                if not top:
                    raise self.error(tok, "'if' is not closed with 'end'")
                return body
            if tok.kind == "name" and tok.text in stops:
                return body
            if tok.kind == "name" and tok.text == "function" and top:
                raise self.error(tok, "a second function in a case file is not understood")
            if tok.kind == "name" and tok.text == "end" and top:
                self.lex.take()  # 'end' closing the case function, if nothing follows
                self._skip_newlines()
                if self.lex.peek().kind != "eof":
                    raise self.error(tok, "'end' without an 'if'")
                return body
            body.append(self._statement())

    def _statement(self) -> Node:
        """One statement: ``if``, ``[A, B, ...] = idx_*``, an assignment or a command."""
        tok = self.lex.peek()
        if tok.kind == "name" and tok.text in _KEYWORDS:
            return self._keyword_statement(tok)
        if tok.kind == "op" and tok.text == "[":
            multi = self._try_multi_assign()
            if multi is not None:
                return multi
        expr = self._expr()
        nxt = self.lex.peek()
        if nxt.kind == "op" and nxt.text == "=":
            return self._assignment(tok, expr)
        if isinstance(expr, Name) and (expr.name == "define_constants"
                                       or expr.name in IDX_FUNCTIONS):
            self._end_statement()
            return Command(tok.line, expr.name)
        raise self.error(tok, "a statement that is not an assignment is not understood")

    def _keyword_statement(self, tok: Tok) -> If:
        """A statement that starts with a keyword: ``if``, the only one understood."""
        if tok.text == "if":
            return self._if()
        if tok.text == "end":
            raise self.error(tok, "'end' without an 'if'")
        raise self.error(tok, f"the statement '{tok.text}' is not understood "
                              "(case files are read, never run)")

    def _assignment(self, tok: Tok, target: Node) -> Assign:
        """``target = value`` with the ``=`` next (``tok``: the statement's first token)."""
        self.lex.take()
        if not isinstance(target, (Name, Field, Index)) or not _assignable(target):
            raise self.error(tok, "cannot assign to this expression")
        self.assigning = _target_name(target) + ": "
        value = self._expr()
        self.assigning = ""
        self._end_statement()
        return Assign(tok.line, target, value)

    def _try_multi_assign(self) -> MultiAssign | None:
        """``[A, B, ...] = idx_bus`` (looked for by scanning ahead in the text)."""
        save = (self.lex.pos, self.lex.line, self.lex.prev_kind, self.lex._peeked)
        line = self.lex.peek().line
        names = self._bracketed_names()
        if names and self.lex.peek().text == "=":
            self.lex.take()
            fn = self.lex.take()
            if fn.kind != "name" or fn.text not in IDX_FUNCTIONS:
                raise self.error(fn, f"[...] = {fn.text}: only MATPOWER's "
                                     f"{', '.join(IDX_FUNCTIONS)} give several outputs here")
            if len(names) > len(IDX_FUNCTIONS[fn.text]):
                raise self.error(fn, f"{fn.text} has {len(IDX_FUNCTIONS[fn.text])} outputs, "
                                     f"{len(names)} asked for")
            self._end_statement()
            return MultiAssign(line, names, fn.text)
        self.lex.pos, self.lex.line, self.lex.prev_kind, self.lex._peeked = save
        return None

    def _bracketed_names(self) -> list[str]:
        """The names of ``[A, B, ...]`` at the cursor; none if it holds anything else."""
        self.lex.take()  # '['
        names: list[str] = []
        while True:
            tok = self.lex.take()
            if tok.kind == "name" and tok.text not in _KEYWORDS:
                names.append(tok.text)
            elif tok.text == "," or tok.kind == "nl":
                continue
            elif tok.text == "]":
                return names
            else:
                return []

    def _end_statement(self) -> None:
        tok = self.lex.peek()
        if tok.kind in ("nl", "eof") or tok.text in (";", ","):
            if tok.kind != "eof":
                self.lex.take()
            return
        raise self.error(tok, f"unexpected {_describe(tok)} (expected the end of the statement)")

    def _if(self) -> If:
        line = self.lex.take().line
        branches: list[tuple[Node, list[Node]]] = []
        cond = self._expr()
        body = self._block(stops=("elseif", "else", "end"))
        branches.append((cond, body))
        orelse: list[Node] = []
        while True:
            tok = self.lex.take()
            if tok.text == "elseif":
                cond = self._expr()
                branches.append((cond, self._block(stops=("elseif", "else", "end"))))
            elif tok.text == "else":
                orelse = self._block(stops=("end",))
            else:  # end
                self._end_statement()
                return If(line, branches, orelse)

    # -------------------------------------------------------------- expressions

    def _expr(self) -> Node:
        return self._range()

    def _range(self) -> Node:
        start = self._binary(0)
        tok = self.lex.peek()
        if tok.kind == "op" and tok.text == ":" and not self._element_break(tok):
            self.lex.take()
            second = self._binary(0)
            nxt = self.lex.peek()
            if nxt.kind == "op" and nxt.text == ":" and not self._element_break(nxt):
                self.lex.take()
                return Range(tok.line, start, second, self._binary(0))
            return Range(tok.line, start, None, second)
        return start

    def _binary(self, level: int) -> Node:
        if level == len(_BINARY_LEVELS):
            return self._additive()
        left = self._binary(level + 1)
        while True:
            tok = self.lex.peek()
            if tok.kind == "op" and tok.text in _BINARY_LEVELS[level]:
                self.lex.take()
                left = Binary(tok.line, tok.text, left, self._binary(level + 1))
            else:
                return left

    def _element_break(self, tok: Tok) -> bool:
        """Inside [ ] a blank before a + or - that is not followed by one starts an element."""
        if self.depth == 0 or self.paren > 0 or not tok.space_before:
            return False
        if tok.text not in ("+", "-"):
            return False
        nxt = self.lex.text[self.lex.pos : self.lex.pos + 1]
        return nxt not in (" ", "\t")

    def _additive(self) -> Node:
        left = self._multiplicative()
        while True:
            tok = self.lex.peek()
            if tok.kind == "op" and tok.text in _ADD and not self._element_break(tok):
                self.lex.take()
                left = Binary(tok.line, tok.text, left, self._multiplicative())
            else:
                return left

    def _multiplicative(self) -> Node:
        left = self._unary()
        while True:
            tok = self.lex.peek()
            if tok.kind == "op" and tok.text in _MUL:
                self.lex.take()
                left = Binary(tok.line, tok.text, left, self._unary())
            else:
                return left

    def _unary(self) -> Node:
        tok = self.lex.peek()
        if tok.kind == "op" and tok.text in ("-", "+", "~", "!"):
            self.lex.take()
            return Unary(tok.line, "~" if tok.text == "!" else tok.text, self._unary())
        return self._power()

    def _power(self) -> Node:
        base = self._postfix()
        while True:
            tok = self.lex.peek()
            if tok.kind == "op" and tok.text in ("^", ".^"):
                self.lex.take()
                # MATLAB: 2^-1 reads the sign with the exponent
                nxt = self.lex.peek()
                if nxt.kind == "op" and nxt.text in ("-", "+", "~", "!"):
                    self.lex.take()
                    op = "~" if nxt.text == "!" else nxt.text
                    exponent: Node = Unary(nxt.line, op, self._postfix())
                else:
                    exponent = self._postfix()
                base = Binary(tok.line, tok.text, base, exponent)
            else:
                return base

    def _postfix(self) -> Node:
        node = self._primary()
        while True:
            tok = self.lex.peek()
            if tok.kind != "op":
                return node
            if tok.text == "(" and not (self.depth and self.paren == 0 and tok.space_before):
                self.lex.take()
                node = Index(tok.line, node, self._args())
            elif tok.text == "." and not tok.space_before:
                self.lex.take()
                name = self.lex.take()
                if name.kind != "name":
                    raise self.error(name, f"expected a field name after '.', found "
                                           f"{_describe(name)}")
                node = Field(tok.line, node, name.text)
            elif tok.text in ("'", ".'"):
                self.lex.take()
                node = Postfix(tok.line, tok.text, node)
            else:
                return node

    def _args(self) -> list[Node]:
        self.paren += 1
        self.in_index += 1
        args: list[Node] = []
        if self.lex.peek().text == ")":
            self.lex.take()
        else:
            while True:
                tok = self.lex.peek()
                if tok.kind == "op" and tok.text == ":" :
                    self.lex.take()
                    nxt = self.lex.peek()
                    if nxt.text not in (",", ")"):
                        raise self.error(nxt, "a ':' in an index stands alone")
                    args.append(Colon(tok.line))
                else:
                    args.append(self._expr())
                sep = self.lex.take()
                if sep.text == ")":
                    break
                if sep.text != ",":
                    raise self.error(sep, f"expected ',' or ')', found {_describe(sep)}")
        self.paren -= 1
        self.in_index -= 1
        return args

    def _primary(self) -> Node:
        tok = self.lex.take()
        if tok.kind == "num":
            return Num(tok.line, tok.value)
        if tok.kind == "str":
            return Str(tok.line, tok.value)
        if tok.kind == "name":
            if tok.text == "end" and self.in_index:
                return End(tok.line)
            if tok.text in _KEYWORDS:
                raise self.error(tok, f"unexpected '{tok.text}'")
            return Name(tok.line, tok.text)
        if tok.kind == "op" and tok.text == "(":
            return self._parenthesized()
        if tok.kind == "op" and tok.text in ("[", "{"):
            return self._matrix(tok)
        raise self.error(tok, f"unexpected {_describe(tok)}")

    def _parenthesized(self) -> Node:
        """``(expr)`` after its ``(``: inside, blanks do not separate matrix elements."""
        saved = self.depth
        self.depth, self.paren = 0, self.paren + 1
        inner = self._expr()
        self.depth, self.paren = saved, self.paren - 1
        self._expect(")")
        return inner

    def _matrix(self, open_tok: Tok) -> Matrix:
        """``[...]`` or ``{...}`` after its bracket ``open_tok``; inside, blanks separate
        elements whatever parentheses the matrix is in."""
        close = "]" if open_tok.text == "[" else "}"
        saved_paren = self.paren
        self.depth, self.paren = self.depth + 1, 0
        rows = self._matrix_rows(open_tok, close)
        self.depth, self.paren = self.depth - 1, saved_paren
        return Matrix(open_tok.line, rows, cell=close == "}")

    def _matrix_rows(self, open_tok: Tok, close: str) -> list[Row]:
        """The rows of a matrix up to its ``close`` bracket, separated by ``;`` or new lines;
        a row of plain numbers is read whole by the lexer (``fast``)."""
        rows: list[Row] = []
        current: list[Node] = []
        row_line = open_tok.line
        while True:
            if not current and self.fast and close == "]":
                values = self.lex.fast_row()
                if values is not None:
                    rows.append(Row(row_line, values=values))
                    row_line = self.lex.line
                    continue
            tok = self.lex.peek()
            if tok.kind == "eof":
                raise self.error(open_tok, f"{self.assigning}'{open_tok.text}' is not closed "
                                           f"with '{close}'")
            if tok.kind == "op" and tok.text == close:
                self.lex.take()
                break
            if tok.kind == "nl" or (tok.kind == "op" and tok.text == ";"):
                self.lex.take()
                if current:
                    rows.append(Row(row_line, elems=current))
                    current = []
                row_line = tok.line + 1 if tok.kind == "nl" else tok.line
                continue
            if tok.kind == "op" and tok.text == ",":
                self.lex.take()
                continue
            if tok.kind == "op" and tok.text in ("]", "}", ")"):
                raise self.error(tok, f"'{tok.text}' where '{close}' closes the "
                                      f"'{open_tok.text}' of line {open_tok.line}")
            if not current:
                row_line = tok.line
            current.append(self._expr())
        if current:
            rows.append(Row(row_line, elems=current))
        return rows


def _assignable(node: Node) -> bool:
    if isinstance(node, Name):
        return True
    if isinstance(node, Field):
        return _assignable(node.base)
    if isinstance(node, Index):
        return isinstance(node.base, (Name, Field)) and _assignable(node.base)
    return False


def _target_name(node: Node) -> str:
    if isinstance(node, Name):
        return node.name
    if isinstance(node, Field):
        return f"{_target_name(node.base)}.{node.name}"
    if isinstance(node, Index):
        return f"{_target_name(node.base)}(...)"
    return "?"


def _describe(tok: Tok) -> str:
    if tok.kind == "eof":
        return "the end of the file"
    if tok.kind == "nl":
        return "the end of the line"
    if tok.kind == "str":
        return f"the string {tok.text!r}"
    return repr(tok.text)


# ----------------------------------------------------------------------------- values


@dataclass
class Cell:
    """A cell array: rows of values (strings, numbers)."""

    rows: list[list[Any]]


@dataclass
class MCase:
    """What a case file evaluates to: the case struct's fields and where they came from."""

    fields: dict[str, Any]  # field -> np.ndarray (2-D float), str or Cell
    row_lines: dict[str, list[int]]  # matrix field -> line of each row (from its literal)
    field_lines: dict[str, int]  # field -> line of its (last) assignment
    output: str  # the struct's name in the file
    function: str | None


_UNARY_FUNCS = {
    "sqrt": np.sqrt, "exp": np.exp, "log": np.log, "log10": np.log10, "abs": np.abs,
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "asin": np.arcsin, "acos": np.arccos,
    "atan": np.arctan, "floor": np.floor, "ceil": np.ceil, "fix": np.trunc,
    "round": lambda a: np.where(a >= 0, np.floor(a + 0.5), np.ceil(a - 0.5)),
}
_REAL_DOMAIN = {"sqrt": (0, None), "log": (0, None), "log10": (0, None),
                "asin": (-1, 1), "acos": (-1, 1)}


def _left_divide(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return b / a


# Evaluator._elementwise's operators of two float arrays (``*``, ``/``, ``\`` and ``^`` come
# here where one side is a scalar): arithmetic, then comparisons.
_ARITHMETIC: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "+": operator.add, "-": operator.sub, "*": operator.mul, ".*": operator.mul,
    "/": operator.truediv, "./": operator.truediv, "\\": _left_divide, ".\\": _left_divide,
    "^": operator.pow, ".^": operator.pow,
}
_COMPARISONS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge,
    "==": operator.eq, "~=": operator.ne, "!=": operator.ne,
}


class Evaluator:
    """Runs a syntax tree's statements: the variables they bind, and the line of the last
    assignment of each struct field and of each row of a matrix literal assigned to one."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.vars: dict[str, Any] = {}
        self.row_lines: dict[tuple[str, str], list[int]] = {}
        self.field_lines: dict[tuple[str, str], int] = {}
        self.ends: list[int] = []  # sizes of the dimensions being indexed ('end')

    def error(self, node: Node, msg: str) -> MFileError:
        return MFileError(f"{self.where}:{node.line}: {msg}")

    # -------------------------------------------------------------- statements

    def run(self, body: list[Node]) -> None:
        """Run the statements of ``body`` in order."""
        for stmt in body:
            if isinstance(stmt, Assign):
                self._assign(stmt)
            elif isinstance(stmt, MultiAssign):
                self._multi_assign(stmt)
            elif isinstance(stmt, Command):
                self._command(stmt)
            elif isinstance(stmt, If):
                self._if(stmt)
            else:  # pragma: no cover - the parser makes no other statement
                raise self.error(stmt, "statement not understood")

    def _multi_assign(self, stmt: MultiAssign) -> None:
        """``[A, B, ...] = idx_bus``: the function's first outputs, in its order."""
        for name, (_, col) in zip(stmt.names, IDX_FUNCTIONS[stmt.function], strict=False):
            self.vars[name] = np.array([[float(col)]])

    def _command(self, stmt: Command) -> None:
        """``define_constants`` binds the outputs of every idx_* function; a bare ``idx_bus``
        binds nothing (as in MATLAB)."""
        if stmt.name != "define_constants":
            return
        for fn in IDX_FUNCTIONS:
            for name, col in IDX_FUNCTIONS[fn]:
                self.vars[name] = np.array([[float(col)]])

    def _if(self, stmt: If) -> None:
        """The body of the first branch whose condition holds, else the ``else`` body."""
        for cond, body in stmt.branches:
            if self._truth(cond):
                self.run(body)
                return
        self.run(stmt.orelse)

    def _truth(self, cond: Node) -> bool:
        value = self.eval(cond)
        if not isinstance(value, np.ndarray):
            raise self.error(cond, "the condition of 'if' is not a number")
        if value.size and np.any(np.isnan(value.astype(float))):
            raise self.error(cond, "the condition of 'if' is NaN")
        return bool(value.size) and bool(np.all(value != 0))

    def _assign(self, stmt: Assign) -> None:
        target, value = stmt.target, self.eval(stmt.value)
        if isinstance(target, Name):
            self.vars[target.name] = value
            return
        index: list[Node] | None = None
        if isinstance(target, Index):
            index, target = target.args, target.base
        path = self._path(target)
        if index is None:
            new = value
        else:
            old = self._lookup_path(path, target, missing_ok=True)
            new = self._indexed_assign(stmt, old, index, value)
        self._store_path(path, new, stmt)
        if len(path) == 2:
            key = (path[0], path[1])
            self.field_lines[key] = stmt.line
            if index is None:
                if isinstance(stmt.value, Matrix) and isinstance(new, np.ndarray):
                    self.row_lines[key] = self._literal_lines(stmt.value, new)
                else:
                    self.row_lines.pop(key, None)

    @staticmethod
    def _literal_lines(node: Matrix, value: np.ndarray) -> list[int]:
        lines = [row.line for row in node.rows]
        return lines if len(lines) == value.shape[0] else [node.line] * value.shape[0]

    def _path(self, node: Node) -> list[str]:
        if isinstance(node, Name):
            return [node.name]
        if isinstance(node, Field):
            return self._path(node.base) + [node.name]
        raise self.error(node, "cannot assign to this expression")

    def _lookup_path(self, path: list[str], node: Node, missing_ok: bool = False) -> Any:
        cur: Any = self.vars
        for k, name in enumerate(path):
            if not isinstance(cur, dict) or name not in cur:
                if missing_ok:
                    return None
                what = ".".join(path[: k + 1])
                raise self.error(node, f"{what} is not defined")
            cur = cur[name]
        return cur

    def _store_path(self, path: list[str], value: Any, node: Node) -> None:
        cur = self.vars
        for name in path[:-1]:
            nxt = cur.get(name)
            if nxt is None:
                nxt = cur[name] = {}
            if not isinstance(nxt, dict):
                raise self.error(node, f"{name} is not a struct")
            cur = nxt
        cur[path[-1]] = value

    def _indexed_assign(self, stmt: Assign, old: Any, index: list[Node], value: Any) -> Any:
        """``old`` (None: not yet assigned) with ``old(index) = value`` done."""
        if old is None:
            old = np.zeros((0, 0))
        if not isinstance(old, np.ndarray) or not isinstance(value, np.ndarray):
            raise self.error(stmt, "indexed assignment to something that is not a matrix")
        arr = old.astype(float)
        if len(index) == 1:
            return self._assign_linear(stmt, arr, index[0], value)
        if len(index) != 2:
            raise self.error(stmt, "only one or two indices are understood")
        return self._assign_rows_cols(stmt, arr, index[0], index[1], value)

    def _assign_linear(self, stmt: Assign, arr: np.ndarray, arg: Node, value: np.ndarray
                       ) -> np.ndarray:
        """``arr(arg) = value`` of a vector (or an empty matrix), grown with zeros."""
        if arr.size == 0 and arr.shape == (0, 0):
            arr = np.zeros((1, 0))
        if 1 not in arr.shape:
            raise self.error(stmt, "linear indexed assignment into a matrix is not "
                                   "understood; index rows and columns")
        flat = arr.reshape(-1)
        idx = self._index(stmt, arg, flat.size, grow=True)
        if idx.size and idx.max() >= flat.size:
            flat = np.r_[flat, np.zeros(idx.max() + 1 - flat.size)]
        flat[idx] = self._fit(stmt, value, (idx.size,))
        return flat.reshape(1, -1) if arr.shape[0] <= 1 else flat.reshape(-1, 1)

    def _assign_rows_cols(self, stmt: Assign, arr: np.ndarray, row_arg: Node, col_arg: Node,
                          value: np.ndarray) -> np.ndarray:
        """``arr(row_arg, col_arg) = value``, ``arr`` grown with zeros to hold them."""
        rows = self._index(stmt, row_arg, arr.shape[0], grow=True)
        cols = self._index(stmt, col_arg, arr.shape[1], grow=True)
        need = (max(arr.shape[0], rows.max() + 1 if rows.size else 0),
                max(arr.shape[1], cols.max() + 1 if cols.size else 0))
        if need != arr.shape:
            grown = np.zeros(need)
            grown[: arr.shape[0], : arr.shape[1]] = arr
            arr = grown
        arr[np.ix_(rows, cols)] = self._fit(stmt, value, (rows.size, cols.size))
        return arr

    def _fit(self, node: Node, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        value = value.astype(float)
        if value.size == 1:
            return np.full(shape, value.reshape(-1)[0])
        if value.shape == shape:
            return value
        if value.size == math.prod(shape) and (len(shape) == 1 or
                                                (1 in value.shape and 1 in shape)):
            return value.reshape(shape, order="F")
        raise self.error(node, f"cannot assign a {value.shape[0]}x{value.shape[1]} value to "
                               f"{'x'.join(map(str, shape))} elements")

    # -------------------------------------------------------------- expressions

    def eval(self, node: Node) -> Any:
        """The value of an expression: a 2-D array, a string, a struct (dict) or a Cell."""
        evaluate = _EXPRESSIONS.get(type(node))
        if evaluate is None:  # pragma: no cover - the parser makes no other expression
            raise self.error(node, "expression not understood")
        return evaluate(self, node)

    def _num(self, node: Num) -> np.ndarray:
        return np.array([[node.value]])

    def _str(self, node: Str) -> str:
        return node.value

    def _name(self, node: Name) -> Any:
        """A variable, a constant, a function called without arguments or an idx_* function
        (its first output)."""
        if node.name in self.vars:
            return self.vars[node.name]
        if node.name in _CONSTANTS:
            return np.array([[_CONSTANTS[node.name]]])
        if node.name in _UNARY_FUNCS or node.name in _OTHER_FUNCS:
            return self._call(node, node.name, [])
        if node.name in IDX_FUNCTIONS:
            return np.array([[float(IDX_FUNCTIONS[node.name][0][1])]])
        raise self.error(node, f"unknown name '{node.name}'")

    def _end(self, node: End) -> np.ndarray:
        """``end`` in an index: the size of the dimension indexed."""
        if not self.ends:
            raise self.error(node, "'end' outside an index")
        return np.array([[float(self.ends[-1])]])

    def _field(self, node: Field) -> Any:
        base = self.eval(node.base)
        if not isinstance(base, dict):
            raise self.error(node, f"'.{node.name}' of something that is not a struct")
        if node.name not in base:
            raise self.error(node, f"the struct has no field '{node.name}'")
        return base[node.name]

    def _unary(self, node: Unary) -> np.ndarray:
        val = self._numeric(node.operand)
        if node.op == "-":
            return -val.astype(float)
        if node.op == "+":
            return val.astype(float)
        return val == 0

    def _transpose(self, node: Postfix) -> np.ndarray:
        return self._numeric(node.operand).T

    def _colon(self, node: Colon) -> Any:
        raise self.error(node, "':' outside an index")

    def _numeric(self, node: Node) -> np.ndarray:
        value = self.eval(node)
        if isinstance(value, str):
            raise self.error(node, f"the string {value!r} where a number is needed")
        if not isinstance(value, np.ndarray):
            raise self.error(node, "a number is needed here")
        return value

    def _binary(self, node: Binary) -> np.ndarray:
        """A binary operator: ``&&`` and ``||`` short-circuit; ``*``, ``/``, ``\\`` and ``^``
        of two matrices are matrix operations; the rest work element by element."""
        if node.op in ("&&", "||"):
            return self._short_circuit(node)
        a = self._numeric(node.left)
        b = self._numeric(node.right)
        scalar = a.size == 1 or b.size == 1
        if node.op in ("*", "/", "\\", "^") and not scalar:
            return self._matrix_operation(node, a, b)
        if a.shape != b.shape and not scalar:
            try:
                np.broadcast_shapes(a.shape, b.shape)
            except ValueError:
                raise self.error(node, f"sizes {a.shape[0]}x{a.shape[1]} and "
                                       f"{b.shape[0]}x{b.shape[1]} do not match "
                                       f"for '{node.op}'") from None
        return self._elementwise(node, a.astype(float), b.astype(float))

    def _short_circuit(self, node: Binary) -> np.ndarray:
        """``&&`` or ``||``: the right side is evaluated only if the left one does not
        decide."""
        left = self._truth(node.left)
        if node.op == "&&" and not left:
            return np.array([[False]])
        if node.op == "||" and left:
            return np.array([[True]])
        return np.array([[self._truth(node.right)]])

    def _matrix_operation(self, node: Binary, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``*``, ``/``, ``\\`` or ``^`` of two matrices: only the product is understood."""
        if node.op == "*":
            if a.shape[1] != b.shape[0]:
                raise self.error(node, f"matrix product of {a.shape[0]}x{a.shape[1]} and "
                                       f"{b.shape[0]}x{b.shape[1]}")
            return a.astype(float) @ b.astype(float)
        raise self.error(node, f"'{node.op}' of two matrices is not understood "
                               f"(use '.{node.op}' for element-wise)")

    def _elementwise(self, node: Binary, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """An element-wise operator of two float arrays (or a scalar and an array)."""
        op = node.op
        if op in _ARITHMETIC:
            with np.errstate(all="ignore"):
                if op in ("^", ".^") and np.any((a < 0) & (b != np.round(b))):
                    raise self.error(node, "a negative number to a fractional power "
                                           "(a complex result)")
                return _ARITHMETIC[op](a, b)
        if op in _COMPARISONS:
            return _COMPARISONS[op](a, b)
        if op in ("&", "|"):
            if np.any(np.isnan(a)) or np.any(np.isnan(b)):
                raise self.error(node, f"NaN in a logical '{op}'")
            return (a != 0) & (b != 0) if op == "&" else (a != 0) | (b != 0)
        raise self.error(node, f"operator '{op}' not understood")  # pragma: no cover

    def _range(self, node: Range) -> np.ndarray:
        start = self._scalar(node.start)
        stop = self._scalar(node.stop)
        step = 1.0 if node.step is None else self._scalar(node.step)
        if step == 0 or not all(map(math.isfinite, (start, stop, step))):
            raise self.error(node, "a range needs finite bounds and a non-zero step")
        count = math.floor((stop - start) / step + 1e-10) + 1
        if count > 10_000_000:
            raise self.error(node, "a range of more than 10,000,000 elements")
        return (start + step * np.arange(max(count, 0))).reshape(1, -1)

    def _scalar(self, node: Node) -> float:
        value = self._numeric(node)
        if value.size != 1:
            raise self.error(node, "a single number is needed here")
        return float(value.reshape(-1)[0])

    def _matrix(self, node: Matrix) -> Any:
        """A matrix literal: its rows stacked, each as wide as the first (a Cell for
        ``{...}``)."""
        if node.cell:
            return Cell([[self.eval(e) for e in row.elems or []] for row in node.rows])
        blocks: list[np.ndarray] = []
        first: tuple[int, int] | None = None  # the first row's width and line
        for fast, group in itertools.groupby(node.rows, key=lambda row: row.values is not None):
            if fast:  # consecutive rows of plain numbers: one block
                rows = list(group)
                values = [row.values for row in rows if row.values is not None]  # every row
                first = self._first_row(node, first, [len(v) for v in values],
                                        [row.line for row in rows])
                blocks.append(np.array(values, dtype=float))
                continue
            for row in group:
                block = self._row_block(row)
                if block is not None:
                    first = self._first_row(node, first, [block.shape[1]], [row.line])
                    blocks.append(block)
        if not blocks:
            return np.zeros((0, 0))
        return blocks[0] if len(blocks) == 1 else np.vstack(blocks)

    def _first_row(self, node: Matrix, first: tuple[int, int] | None, widths: list[int],
                   lines: list[int]) -> tuple[int, int]:
        """Rows of ``widths`` at ``lines`` checked against the matrix's first row ``first``
        (width, line) or, with none yet, against the first of them (a message then names the
        line of the matrix's bracket); returns the first row."""
        want, want_line = first if first is not None else (widths[0], node.line)
        for width, line in zip(widths, lines, strict=True):
            if width != want:
                raise MFileError(
                    f"{self.where}:{line}: matrix row has {width} columns, "
                    f"the first row (line {want_line}) has {want}"
                )
        return first if first is not None else (widths[0], lines[0])

    def _row_block(self, row: Row) -> np.ndarray | None:
        """A parsed matrix row: its elements side by side (None if they are all empty)."""
        parts = [self._numeric(e) for e in row.elems or []]
        parts = [p for p in parts if p.size or p.shape[0]]
        if not parts:
            return None
        height = parts[0].shape[0]
        for p in parts:
            if p.shape[0] != height:
                raise MFileError(f"{self.where}:{row.line}: elements of a matrix row "
                                 "have different numbers of rows")
        return np.hstack([p.astype(float) for p in parts])

    def _index_or_call(self, node: Index) -> Any:
        base = node.base
        if isinstance(base, Name) and base.name not in self.vars:
            return self._call(base, base.name, node.args)
        value = self.eval(base)
        if isinstance(value, str):
            value = np.array([[float(ord(c)) for c in value]]).reshape(1, -1)
        if not isinstance(value, np.ndarray):
            raise self.error(node, "indexing something that is not a matrix")
        if len(node.args) == 1:
            flat = value.reshape(-1, order="F")
            idx = self._index(node, node.args[0], flat.size)
            out = flat[idx]
            mask_arg = node.args[0]
            if isinstance(mask_arg, Colon):
                return out.reshape(-1, 1)
            return out.reshape(1, -1) if value.shape[0] == 1 else out.reshape(-1, 1)
        if len(node.args) != 2:
            raise self.error(node, "only one or two indices are understood")
        rows = self._index(node, node.args[0], value.shape[0])
        cols = self._index(node, node.args[1], value.shape[1])
        return value[np.ix_(rows, cols)]

    def _index(self, node: Node, arg: Node, size: int, grow: bool = False) -> np.ndarray:
        """0-based positions for one index argument of a dimension of ``size``."""
        if isinstance(arg, Colon):
            return np.arange(size)
        self.ends.append(size)
        try:
            value = self._numeric(arg)
        finally:
            self.ends.pop()
        if value.dtype == bool:
            mask = value.reshape(-1, order="F")
            if mask.size > size and np.any(mask[size:]):
                raise self.error(node, "a logical index is longer than the dimension")
            return np.flatnonzero(mask[:size])
        flat = value.reshape(-1, order="F").astype(float)
        if flat.size and (np.any(flat != np.round(flat)) or np.any(flat < 1)
                          or not np.all(np.isfinite(flat))):
            raise self.error(node, "an index must be a positive integer")
        idx = flat.astype(np.int64) - 1
        if not grow and idx.size and idx.max() >= size:
            raise self.error(node, f"index {idx.max() + 1} exceeds the dimension ({size})")
        if grow and idx.size and idx.max() >= 10_000_000:
            raise self.error(node, "an index above 10,000,000")
        return idx

    def _call(self, node: Node, name: str, args: list[Node]) -> Any:
        if name in _UNARY_FUNCS:
            if len(args) != 1:
                raise self.error(node, f"{name} takes one argument")
            x = self._numeric(args[0]).astype(float)
            lo, hi = _REAL_DOMAIN.get(name, (None, None))
            if (lo is not None and np.any(x < lo)) or (hi is not None and np.any(x > hi)):
                raise self.error(node, f"{name} of a number outside its real domain "
                                       "(a complex result)")
            with np.errstate(divide="ignore"):
                return _UNARY_FUNCS[name](x)
        if name in _OTHER_FUNCS:
            return _OTHER_FUNCS[name](self, node, args)
        raise self.error(node, f"the function '{name}' is not understood "
                               "(case files are read, never run)")


# Evaluator.eval's method for each kind of expression node.
_EXPRESSIONS: dict[type[Node], Callable[[Evaluator, Any], Any]] = {
    Num: Evaluator._num, Str: Evaluator._str, Name: Evaluator._name, End: Evaluator._end,
    Field: Evaluator._field, Index: Evaluator._index_or_call, Binary: Evaluator._binary,
    Unary: Evaluator._unary, Postfix: Evaluator._transpose, Range: Evaluator._range,
    Matrix: Evaluator._matrix, Colon: Evaluator._colon,
}


def _fn_isinf(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
    _nargs(ev, node, "isinf", args, 1)
    return np.isinf(ev._numeric(args[0]).astype(float))


def _fn_isnan(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
    _nargs(ev, node, "isnan", args, 1)
    return np.isnan(ev._numeric(args[0]).astype(float))


def _fn_find(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
    _nargs(ev, node, "find", args, 1)
    x = ev._numeric(args[0])
    idx = np.flatnonzero(x.reshape(-1, order="F") != 0).astype(float) + 1
    return idx.reshape(1, -1) if x.shape[0] == 1 and x.shape[1] != 1 else idx.reshape(-1, 1)


def _reduce(fn: Any, name: str) -> Any:
    def call(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
        _nargs(ev, node, name, args, 1)
        x = ev._numeric(args[0]) != 0
        if 1 in x.shape:
            return np.array([[fn(x)]])
        return fn(x, axis=0, keepdims=True)

    return call


def _filled(value: float, name: str) -> Any:
    def call(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
        dims = [ev._scalar(a) for a in args] or [1.0]
        if len(dims) == 1:
            dims = dims * 2
        if len(dims) != 2 or any(d < 0 or d != int(d) or d > 10_000_000 for d in dims):
            raise ev.error(node, f"{name} takes one or two non-negative integer sizes")
        if dims[0] * dims[1] > 50_000_000:
            raise ev.error(node, f"{name}: a matrix of more than 50,000,000 elements")
        return np.full((int(dims[0]), int(dims[1])), value)

    return call


def _fn_size(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
    if len(args) not in (1, 2):
        raise ev.error(node, "size takes one or two arguments")
    value = ev.eval(args[0])
    if isinstance(value, Cell):
        shape: tuple[int, ...] = (len(value.rows), len(value.rows[0]) if value.rows else 0)
    elif isinstance(value, str):
        shape = (1, len(value))
    elif isinstance(value, np.ndarray):
        shape = value.shape
    else:
        raise ev.error(node, "size of a struct is not understood")
    if len(args) == 2:
        dim = ev._scalar(args[1])
        if dim not in (1.0, 2.0):
            raise ev.error(node, "size(X, DIM) with DIM 1 or 2")
        return np.array([[float(shape[int(dim) - 1])]])
    return np.array([[float(shape[0]), float(shape[1])]])


def _fn_numel(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
    _nargs(ev, node, "numel", args, 1)
    return np.array([[float(ev._numeric(args[0]).size)]])


def _fn_length(ev: Evaluator, node: Node, args: list[Node]) -> np.ndarray:
    _nargs(ev, node, "length", args, 1)
    x = ev._numeric(args[0])
    return np.array([[float(max(x.shape) if x.size else 0)]])


def _nargs(ev: Evaluator, node: Node, name: str, args: list[Node], n: int) -> None:
    if len(args) != n:
        raise ev.error(node, f"{name} takes {n} argument{'s' if n > 1 else ''}")


_OTHER_FUNCS: dict[str, Any] = {
    "isinf": _fn_isinf, "isnan": _fn_isnan, "find": _fn_find,
    "any": _reduce(np.any, "any"), "all": _reduce(np.all, "all"),
    "zeros": _filled(0.0, "zeros"), "ones": _filled(1.0, "ones"),
    "size": _fn_size, "numel": _fn_numel, "length": _fn_length,
}


# ----------------------------------------------------------------------------- entry points


def parse(text: str, where: str = "<case>", fast: bool = True) -> Program:
    """The syntax tree of a MATLAB text in the subset (``fast``: plain rows by regex)."""
    try:
        return Parser(text, where, fast=fast).program()
    except RecursionError:
        raise MFileError(f"{where}: expressions nested too deeply") from None


def evaluate_expression(text: str, where: str = "<expr>") -> Any:
    """The value of one expression (for tests and tools): ``evaluate_expression('1+2')``."""
    program = parse(f"x__ = {text};", where)
    ev = Evaluator(where)
    try:
        ev.run(program.body)
    except RecursionError:
        raise MFileError(f"{where}:1: expression nested too deeply") from None
    return ev.vars["x__"]


def read_mfile(text: str, where: str = "<case>", fast: bool = True) -> MCase:
    """Evaluate a case file's text; the struct it returns with the lines of its rows."""
    program = parse(text, where, fast=fast)
    if program.output == "chgtab":
        raise MFileError(
            f"{where}: not a case: the file returns a change table (chgtab: contingencies or "
            "scenarios for MATPOWER's apply_changes)"
        )
    ev = Evaluator(where)
    try:
        ev.run(program.body)
    except RecursionError:
        raise MFileError(f"{where}: expressions nested too deeply") from None
    out = ev.vars.get(program.output)
    if not isinstance(out, dict):
        what = "is never assigned" if out is None else "is not a struct"
        raise MFileError(f"{where}: '{program.output}', the case the file returns, {what}")
    name = program.output
    return MCase(
        fields=dict(out),
        row_lines={f: v for (s, f), v in ev.row_lines.items() if s == name},
        field_lines={f: v for (s, f), v in ev.field_lines.items() if s == name},
        output=name,
        function=program.function,
    )
