"""Griffe extension for the API reference: the docstrings' reST bits, in Markdown.

Module constants are documented the Sphinx way, by ``#:`` comment lines just above
the assignment, which griffe does not read: they become the attribute's docstring.
The docstrings are Google style with a few reST constructs that Markdown does
not know: ``:func:`name``` roles, ``.. math::`` blocks and the ``::`` that
introduces a literal block. Left alone they render as stray colons; rewritten
here (at load time, so no source file changes) a role becomes a cross-reference
when its target is rendered in the reference and plain code otherwise (a link
to an unrendered object would break ``mkdocs build --strict``), and a math
block becomes ``$$ … $$`` for arithmatex.
"""

from __future__ import annotations

import pathlib
import re
import textwrap

import griffe

#: Modules with a page in the API reference (``::: ibvs_jax.x`` in docs/api/*.md).
API_DIR = pathlib.Path(__file__).resolve().parents[1] / "api"
DOCUMENTED = {m for page in API_DIR.glob("*.md") for m in re.findall(r"^::: *(\S+)", page.read_text(), re.M)}

ROLE = re.compile(r":(?:py:)?(func|class|data|mod|meth|attr|obj|exc|const):`([^`]+)`")
#: "k: (…) segment index.  t: (…) local parameter." — the code's compact style puts several
#: Args / Attributes entries on one line, two spaces after a full stop; one entry per line renders.
ENTRY = re.compile(r"^(\s+)([A-Za-z_][\w, ]*: .*)$")
NEXT_ENTRY = re.compile(r"(?<=\.)  (?=[A-Za-z_][\w, ]*: )")
MATH = re.compile(r"^( *)\.\. math::[ \t]*\n((?:[ \t]*\n)*)((?:\1[ \t]+\S.*\n|[ \t]*\n)+)", re.M)


def _walk(obj):
    yield obj
    for member in obj.members.values():
        if not member.is_alias:
            yield from _walk(member)


def _rendered(obj) -> bool:
    """Whether mkdocstrings renders ``obj`` (and so gives it an anchor)."""
    if obj.docstring is None:
        return False  # show_if_no_docstring is off
    parts = obj.path.split(".")
    if any(p.startswith("_") and not (p.startswith("__") and p.endswith("__")) for p in parts):
        return False
    module = obj if obj.is_module else obj.module
    if module.path not in DOCUMENTED:
        return False
    if obj is not module and obj.parent is module and module.exports is not None:
        return obj.name in module.exports  # a module with __all__ renders only those
    return True


def _resolve(collection, context, name: str):
    """The rendered object that ``name`` (as written in ``context``'s docstring) names, or None."""
    name = name.lstrip(".")
    scopes = []
    node = context
    while node is not None:  # innermost scope first: class, module, package
        scopes.append(node.path)
        node = node.parent
    candidates = [f"{scope}.{name}" for scope in scopes] + [name]
    for path in candidates:
        try:
            obj = collection.get_member(path)
        except Exception:  # noqa: BLE001  (unknown or unresolvable path: try the next one)
            continue
        try:
            while obj.is_alias:
                obj = obj.final_target
        except Exception:  # noqa: BLE001  (an alias to an external package)
            return None
        return obj if _rendered(obj) else None
    return None


def _comment_doc(attr) -> str | None:
    """The ``#:`` comment block right above a module or class attribute, if any."""
    lines = attr.module.lines
    if not attr.lineno or not lines:
        return None
    block = []
    i = attr.lineno - 2  # the line above the assignment (lineno counts from 1)
    while i >= 0 and lines[i].lstrip().startswith("#:"):
        block.insert(0, lines[i].lstrip()[2:].strip())
        i -= 1
    return "\n".join(block) or None


def _split_entries(text: str) -> str:
    out = []
    for line in text.split("\n"):
        m = ENTRY.match(line)
        if m and NEXT_ENTRY.search(m.group(2)):
            out.extend(m.group(1) + part for part in NEXT_ENTRY.split(m.group(2)))
        else:
            out.append(line)
    return "\n".join(out)


def _math(match: re.Match) -> str:
    body = textwrap.dedent(match.group(3)).strip("\n")
    return f"{match.group(1)}$$\n{body}\n$$\n\n"


class RstToMarkdown(griffe.Extension):
    """Rewrite reST roles, math blocks, ``::`` and one-line entry lists in every docstring."""

    def on_package(self, *, pkg, loader, **kwargs) -> None:  # noqa: ARG002
        collection = loader.modules_collection
        for obj in _walk(pkg):
            if obj.is_attribute and obj.docstring is None:
                text = _comment_doc(obj)
                if text:
                    obj.docstring = griffe.Docstring(text, parent=obj, lineno=obj.lineno)
        for obj in _walk(pkg):
            doc = obj.docstring
            if doc is None:
                continue
            scope = obj if obj.is_module or obj.is_class else obj.parent

            def role(match, scope=scope):
                target = match.group(2)
                shown = target.split(".")[-1] if target.startswith("~") else target
                found = _resolve(collection, scope, target.lstrip("~"))
                return f"[`{shown}`][{found.path}]" if found is not None else f"`{shown}`"

            text = _split_entries(MATH.sub(_math, doc.value))
            text = ROLE.sub(role, text)
            text = re.sub(r"(\S)::$", r"\1:", text, flags=re.M)  # "is::" + indented block = a code block
            doc.value = text
