"""numpydoc docstrings on the public surface: every function and class of
``robq_sim.__all__`` (and each class's public methods defined in robq_sim) has a summary
line and a Parameters section naming exactly the parameters of its signature, a Returns
(or Yields) section where it returns a value, and a Raises section that names exceptions
that exist; their Examples run as doctests. The docstrings are parsed by numpydoc's own parser (``numpydoc.docscrape``),
as python-control's docstring test does; the checker is shown failing on synthetic
docstrings with a missing, an extra or a misspelt parameter before it is trusted.
"""

from __future__ import annotations

import ast
import builtins
import dataclasses
import doctest
import inspect
import textwrap
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from numpydoc.docscrape import NumpyDocString

import robq_sim
from robq_sim import errors
from robq_sim.errors import ConfigError

#: Parameters a signature carries that numpydoc does not document.
IMPLICIT = {"self", "cls"}


def _is_namedtuple(cls: type) -> bool:
    return issubclass(cls, tuple) and hasattr(cls, "_fields")


def _own_signature(cls: type) -> inspect.Signature | None:
    """The signature a user calls the class with, when robq_sim defines it (an ``__init__``
    or ``__new__`` of a robq_sim class, a NamedTuple's or dataclass's fields); None when
    the constructor is inherited from outside robq_sim (an exception, a bare base)."""
    if _is_namedtuple(cls) or dataclasses.is_dataclass(cls):
        return inspect.signature(cls)
    for klass in cls.__mro__:
        if not klass.__module__.startswith("robq_sim"):
            continue
        if "__init__" in vars(klass) or "__new__" in vars(klass):
            return inspect.signature(cls)
    return None


def _documented_names(entries: list[Any]) -> list[str]:
    """Parameter names as numpydoc lists them: "x, y : float" documents two names and
    ``*args`` / ``**kwargs`` are named without their stars."""
    out: list[str] = []
    for entry in entries:
        for name in entry.name.split(","):
            name = name.strip().lstrip("*")
            if name:
                out.append(name)
    return out


def _signature_names(sig: inspect.Signature) -> list[str]:
    return [p.name for p in sig.parameters.values() if p.name not in IMPLICIT]


def _function_node(func: Callable[..., Any]) -> ast.FunctionDef | ast.AsyncFunctionDef | None:
    try:
        src = textwrap.dedent(inspect.getsource(func))
    except (OSError, TypeError):
        return None
    tree = ast.parse(src)
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            return node
    return None


def _own_nodes(fn: ast.AST) -> Iterator[ast.AST]:
    """The nodes of a function's body, without those of functions or classes nested in it."""
    stack = list(ast.iter_child_nodes(fn))
    while stack:
        node = stack.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda | ast.ClassDef):
            continue
        yield node
        stack.extend(ast.iter_child_nodes(node))


def _returns_value(func: Callable[..., Any], node: ast.AST | None) -> tuple[bool, bool]:
    """(returns a value, is a generator), from the return annotation where there is one,
    else from the body's own ``return EXPR`` statements."""
    if node is not None:
        own = list(_own_nodes(node))
        if any(isinstance(n, ast.Yield | ast.YieldFrom) for n in own):
            return True, True
    ann = inspect.signature(func).return_annotation
    if ann is not inspect.Signature.empty:
        return ann not in (None, "None", type(None)), False
    if node is None:
        return False, False
    return any(isinstance(n, ast.Return) and n.value is not None
               and not (isinstance(n.value, ast.Constant) and n.value.value is None)
               for n in own), False


def _raised_robq_errors(func: Callable[..., Any], node: ast.AST | None) -> set[str]:
    """Names of RobqError subclasses the body raises itself (``raise ConfigError(...)``)."""
    if node is None:
        return set()
    scope = getattr(func, "__globals__", {})
    found = set()
    for n in _own_nodes(node):
        if isinstance(n, ast.Raise) and n.exc is not None:
            target = n.exc.func if isinstance(n.exc, ast.Call) else n.exc
            if isinstance(target, ast.Name):
                obj = scope.get(target.id)
                if isinstance(obj, type) and issubclass(obj, robq_sim.RobqError):
                    found.add(target.id)
    return found


def _parse(doc: str | None) -> tuple[NumpyDocString | None, list[str]]:
    if not doc or not doc.strip():
        return None, ["no docstring"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            parsed = NumpyDocString(inspect.cleandoc(doc))
        except ValueError as e:  # e.g. a section given twice
            return None, [f"numpydoc cannot parse it: {e}"]
    return parsed, [f"numpydoc: {w.message}" for w in caught]


def _parameter_problems(parsed: Any, sig: inspect.Signature) -> list[str]:
    """Parameters against the signature: missing, extra, twice, out of order."""
    problems = []
    want = _signature_names(sig)
    have = _documented_names(parsed["Parameters"])
    missing = [n for n in want if n not in have]
    extra = [n for n in have if n not in want]
    if missing:
        problems.append(f"Parameters: missing {missing}")
    if extra:
        problems.append(f"Parameters: documents {extra}, which the signature does not have")
    if len(have) != len(set(have)):
        problems.append(f"Parameters: a name documented twice in {have}")
    if not missing and not extra and have != want:
        problems.append(f"Parameters: order {have}, the signature's is {want}")
    return problems


def _returns_problems(parsed: Any, func: Callable[..., Any]) -> list[str]:
    """A Returns (or Yields) section where the function returns a value (or yields)."""
    value, generator = _returns_value(func, _function_node(func))
    if generator and not parsed["Yields"]:
        return ["no Yields section, and it yields"]
    if value and not generator and not parsed["Returns"]:
        return ["no Returns section, and it returns a value"]
    return []


def _raises_problems(parsed: Any, target: Callable[..., Any], strict: bool) -> list[str]:
    """Raises: (``strict``) each RobqError subclass ``target``'s body raises is named; each
    name is a robq_sim or builtin exception."""
    problems = []
    if strict and inspect.isfunction(target):
        raised = _raised_robq_errors(target, _function_node(target))
        named = {name.strip() for e in parsed["Raises"] for name in (e.type or e.name).split(",")}
        if raised - named:
            problems.append(f"Raises: missing {sorted(raised - named)}")
    for entry in parsed["Raises"]:
        for exc in (entry.type or entry.name).split(","):
            exc = exc.strip()
            if not any(isinstance(getattr(home, exc, None), type) for home in (robq_sim, errors, builtins)):
                problems.append(f"Raises: {exc!r} is neither a robq_sim nor a builtin exception")
    return problems


def check_callable(func: Callable[..., Any], *, sig: inspect.Signature | None = None,
                   doc: str | None = None, wants_returns: bool = True,
                   strict_raises: bool = False, body: Callable[..., Any] | None = None) -> list[str]:
    """The problems of one callable's docstring (empty: it passes). ``strict_raises``: a
    RobqError subclass the body raises itself must be in Raises; ``body``: the function
    whose body is read for that (a class's constructor; default ``func``)."""
    doc = inspect.getdoc(func) if doc is None else doc
    parsed, problems = _parse(doc)
    if parsed is None:
        return problems
    if not "".join(parsed["Summary"]).strip():
        problems.append("no summary line")
    if sig is None:
        try:
            sig = inspect.signature(func)
        except (TypeError, ValueError):
            sig = None
    if sig is not None:
        problems += _parameter_problems(parsed, sig)
    if wants_returns and inspect.isfunction(func):
        problems += _returns_problems(parsed, func)
    problems += _raises_problems(parsed, body if body is not None else func, strict_raises)
    return problems


def _constructor(cls: type) -> Callable[..., Any] | None:
    """The ``__init__`` or ``__new__`` robq_sim defines for ``cls`` (None: inherited from
    outside robq_sim, or generated)."""
    for klass in cls.__mro__:
        if not klass.__module__.startswith("robq_sim"):
            return None
        for name in ("__init__", "__new__", "__post_init__"):
            f = vars(klass).get(name)
            if inspect.isfunction(f):
                return f
    return None


def check_class(cls: type, *, strict_raises: bool = False) -> list[str]:
    """The class docstring (its constructor's parameters, numpydoc style) and its public
    methods defined in robq_sim."""
    problems = []
    ctor = _constructor(cls)
    sig = _own_signature(cls)
    doc = inspect.getdoc(cls)
    if sig is None:
        parsed, probs = _parse(doc)
        problems += probs
        if parsed is not None and not "".join(parsed["Summary"]).strip():
            problems.append("no summary line")
        if parsed is not None and parsed["Parameters"]:
            problems.append("Parameters: documented, but the constructor is not robq_sim's")
    elif _is_namedtuple(cls) or dataclasses.is_dataclass(cls):
        # fields: a Parameters or an Attributes section naming each, in order
        parsed, probs = _parse(doc)
        problems += probs
        if parsed is not None:
            if not "".join(parsed["Summary"]).strip():
                problems.append("no summary line")
            have = _documented_names(parsed["Parameters"] or parsed["Attributes"])
            want = _signature_names(sig)
            if have != want:
                problems.append(f"fields: documented {have}, the fields are {want}")
            if strict_raises and ctor is not None:  # a validating __new__ / __post_init__
                problems += [p for p in check_callable(ctor, sig=inspect.signature(ctor), doc=doc,
                                                       wants_returns=False, strict_raises=True)
                             if p.startswith("Raises")]
    else:
        problems += check_callable(cls, sig=sig, doc=doc, wants_returns=False,
                                   strict_raises=strict_raises, body=ctor)
    for name, member in _public_methods(cls):
        for p in check_method(cls, name, member, strict_raises=strict_raises):
            problems.append(f"{name}: {p}")
    return problems


def _public_methods(cls: type) -> Iterator[tuple[str, Any]]:
    seen = set()
    for klass in cls.__mro__:
        if not klass.__module__.startswith("robq_sim"):
            continue
        for name, member in vars(klass).items():
            if name.startswith("_") or name in seen:
                continue
            if _is_namedtuple(klass) and name in klass._fields:
                continue
            if isinstance(member, staticmethod | classmethod | property) or inspect.isfunction(member):
                seen.add(name)
                yield name, member


def check_method(cls: type, name: str, member: Any, *, strict_raises: bool = False) -> list[str]:
    if isinstance(member, property):
        parsed, problems = _parse(inspect.getdoc(member))
        if parsed is not None and not "".join(parsed["Summary"]).strip():
            problems.append("no summary line")
        return problems
    func = member.__func__ if isinstance(member, staticmethod | classmethod) else member
    sig = inspect.signature(func)
    if isinstance(member, classmethod):
        sig = sig.replace(parameters=list(sig.parameters.values())[1:])
    return check_callable(func, sig=sig, strict_raises=strict_raises)


def public_items() -> list[tuple[str, Any]]:
    out = []
    for name in robq_sim.__all__:
        obj = getattr(robq_sim, name)
        if inspect.isclass(obj) or inspect.isfunction(obj):
            out.append((name, obj))
    return out


# --------------------------------------------------------------------------- the checker


def _good(a: int, b: float = 1.0, *rest: int, scale: float = 2.0, **opts: Any) -> float:
    """Add things.

    Parameters
    ----------
    a : int
        First.
    b : float, optional
        Second.
    *rest : int
        More.
    scale : float
        Factor.
    **opts
        Options.

    Returns
    -------
    float
        The sum.
    """
    return a + b


def test_the_checker_passes_a_complete_docstring() -> None:
    assert check_callable(_good) == []


@pytest.mark.parametrize(("change", "expect"), [
    (("    scale : float\n        Factor.\n", ""), "missing ['scale']"),                 # undocumented
    (("    a : int\n", "    a, c : int\n"), "documents ['c']"),                           # extra
    (("    b : float, optional\n", "    bb : float, optional\n"), "missing ['b']"),      # misspelt
    (("    **opts\n", ""), "missing ['opts']"),                                           # **kwargs
    (("    Returns\n    -------\n    float\n        The sum.\n", ""), "no Returns section"),
    (("Add things.", ""), "no summary line"),
])
def test_the_checker_fails_on_a_broken_docstring(change: tuple[str, str], expect: str) -> None:
    doc = _good.__doc__
    assert doc is not None and change[0] in doc
    problems = check_callable(_good, doc=doc.replace(*change))
    assert any(expect in p for p in problems), problems


def test_the_checker_fails_on_an_undocumented_parameter_of_a_class() -> None:
    class Thing:
        """A thing.

        Parameters
        ----------
        size : float
            Its size, m.
        """

        def __init__(self, size: float, colour: str) -> None:
            self.size, self.colour = size, colour

        def grow(self, by: float) -> float:
            """Grow it.

            Parameters
            ----------
            by : float
                Added size, m.
            """
            return self.size + by

    Thing.__module__ = "robq_sim.synthetic"
    problems = check_class(Thing)
    assert "Parameters: missing ['colour']" in problems, problems
    assert "grow: no Returns section, and it returns a value" in problems, problems


def test_the_checker_reads_raises_of_robq_errors() -> None:
    def f(x: float) -> None:
        """Check x.

        Parameters
        ----------
        x : float
            A value.
        """
        if x < 0:
            raise ConfigError("x: expected >= 0")

    assert check_callable(f, strict_raises=True) == ["Raises: missing ['ConfigError']"]
    assert check_callable(f) == []  # by default a missing Raises is not an error


def test_the_checker_finds_a_missing_raises_on_the_real_surface() -> None:
    # tamper: make_controller's and NoiseModel's docstrings without their Raises section
    for obj in (robq_sim.make_controller, robq_sim.NoiseModel):
        doc = inspect.getdoc(obj)
        assert doc is not None and "Raises\n------\nConfigError" in doc
        cut = doc[:doc.index("Raises\n------")] + doc[doc.index("ConfigError\n") + len("ConfigError\n"):]
        ctor = _constructor(obj) if inspect.isclass(obj) else None
        sig = _own_signature(obj) if inspect.isclass(obj) else None
        problems = check_callable(obj, sig=sig, doc=cut, wants_returns=ctor is None,
                                  strict_raises=True, body=ctor)
        assert "Raises: missing ['ConfigError']" in problems, (obj, problems)


# --------------------------------------------------------------------------- the package


def test_the_public_surface_is_found() -> None:
    names = [n for n, _ in public_items()]
    assert "run" in names and "SetMembershipFilter" in names and "ConfigError" in names
    assert "CONTROLLERS" not in names and "__version__" not in names  # a dict, a str


@pytest.mark.parametrize(("name", "obj"), public_items(), ids=[n for n, _ in public_items()])
def test_public_docstring_is_numpydoc(name: str, obj: Any) -> None:
    problems = (check_class(obj, strict_raises=True) if inspect.isclass(obj)
                else check_callable(obj, strict_raises=True))
    assert problems == [], f"{name}: " + "; ".join(problems)


def test_run_documents_each_of_its_parameters() -> None:
    parsed, _ = _parse(inspect.getdoc(robq_sim.run))
    assert parsed is not None
    names = _documented_names(parsed["Parameters"])
    assert names == _signature_names(inspect.signature(robq_sim.run))
    assert all(entry.desc for entry in parsed["Parameters"])  # each with a description


# --------------------------------------------------------------------------- the examples


def _example_docs() -> list[tuple[str, str]]:
    """(name, docstring) of every public docstring with a ``>>>`` example."""
    out = []
    for name, obj in public_items():
        members = [(name, obj)]
        if inspect.isclass(obj):
            members += [(f"{name}.{m}", getattr(obj, m)) for m, _ in _public_methods(obj)]
        for label, member in members:
            doc = inspect.getdoc(member)
            if doc and ">>>" in doc:
                out.append((label, doc))
    return out


def _run_examples(name: str, doc: str) -> doctest.TestResults:
    test = doctest.DocTestParser().get_doctest(doc, {}, name, None, 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                                   verbose=False)
    runner.run(test, out=lambda s: None)
    return runner.summarize(verbose=False)


def test_the_example_runner_fails_on_a_wrong_output() -> None:
    assert _run_examples("good", ">>> 1 + 1\n2\n").failed == 0
    assert _run_examples("bad", ">>> 1 + 1\n3\n").failed == 1


def test_docstring_examples_run(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # whatever an example writes lands here
    docs = _example_docs()
    assert len(docs) >= 5, [n for n, _ in docs]
    for name, doc in docs:
        res = _run_examples(name, doc)
        assert res.failed == 0 and res.attempted > 0, name
