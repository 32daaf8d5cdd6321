"""Link every "SPEC §N" of the docstrings and guide pages to the specification page (docs/spec.md,
labels ``spec-N``), outside code."""

import re

CITE = re.compile(r"SPEC §(\d)((?:\.\d+)*)")
CODE = re.compile(r"(```.*?```|``.*?``|`[^`\n]*`)", re.S)


def _link_rst(text: str) -> str:
    return CITE.sub(lambda m: f":ref:`SPEC §{m.group(1)}{m.group(2)} <spec-{m.group(1)}>`", text)


def _link_md(text: str) -> str:
    return CITE.sub(lambda m: f"{{ref}}`SPEC §{m.group(1)}{m.group(2)} <spec-{m.group(1)}>`", text)


def _outside_code(text: str, link) -> str:
    parts = CODE.split(text)
    return "".join(part if i % 2 else link(part) for i, part in enumerate(parts))


def process_docstring(app, what, name, obj, options, lines):
    text = _outside_code("\n".join(lines), _link_rst)
    lines[:] = text.split("\n")


def source_read(app, docname, source):
    if docname == "spec" or not str(app.env.doc2path(docname)).endswith(".md"):
        return
    source[0] = _outside_code(source[0], _link_md)


def setup(app):
    app.connect("autodoc-process-docstring", process_docstring)
    app.connect("source-read", source_read)
    return {"parallel_read_safe": True}
