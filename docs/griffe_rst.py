"""Griffe extension for the API pages: the package's reStructuredText roles as Markdown.

The docstrings use Sphinx roles (:func:`~qcar_jax.x.y`, :class:`Poles`, ``literal``) and
``::`` literal blocks; mkdocstrings renders docstrings as Markdown, where those would show
raw. Simple tables become Markdown tables, roles inline code (the name after a ``~``: its last component), double
backquotes single ones, a paragraph's closing ``::`` a ``:`` (the indented block after it is
already a Markdown code block). Only the rendered pages change, not the docstrings.
"""

from __future__ import annotations

import re

from griffe import Extension

ROLE = re.compile(r":(?:func|class|mod|meth|attr|data|obj|exc|const|py:\w+):`(~?)([^`]+)`")


def _role(m: re.Match) -> str:
    name = m.group(2)
    return f"`{name.rsplit('.', 1)[-1] if m.group(1) else name}`"


BORDER = re.compile(r"^ *=+( +=+)+ *$")


def _tables(text: str) -> str:
    """reStructuredText simple tables (``===`` borders, one header row) as Markdown tables."""
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        if BORDER.match(lines[i]) and i + 2 < len(lines) and BORDER.match(lines[i + 2]):
            spans = [m.span() for m in re.finditer(r"=+", lines[i])]
            j = i + 3
            while j < len(lines) and not BORDER.match(lines[j]):
                j += 1
            if j == len(lines):  # no closing border: leave it
                out.append(lines[i])
                i += 1
                continue

            def cells(row, spans=spans):
                bounds = [a for a, _ in spans[1:]] + [None]
                return [row[a:b].strip() for (a, _), b in zip(spans, bounds, strict=True)]

            out.append("| " + " | ".join(cells(lines[i + 1])) + " |")
            out.append("|" + "---|" * len(spans))
            out += ["| " + " | ".join(cells(r)) + " |" for r in lines[i + 3 : j] if r.strip()]
            i = j + 1
        else:
            out.append(lines[i])
            i += 1
    return "\n".join(out)


def to_markdown(text: str) -> str:
    text = _tables(ROLE.sub(_role, text))
    text = re.sub(r"``([^`]+)``", r"`\1`", text)
    return re.sub(r"(?m)(\S)::$", r"\1:", text)


class RstRoles(Extension):
    def on_instance(self, *, obj, **kwargs) -> None:
        if getattr(obj, "docstring", None) is not None:
            obj.docstring.value = to_markdown(obj.docstring.value)
