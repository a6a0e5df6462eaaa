"""Sphinx configuration of the sreach-gym documentation (``make docs``; tests/test_docs.py).

The API reference is derived from the code: for every public package in :data:`API_PACKAGES`
this file writes ``api/generated/<package>.rst`` — the package docstring and one autosummary
table per kind of public name, the names being the package's ``__all__`` — and one page per
public name (``api/generated/<package>.<name>.rst``). A name added to a package's ``__all__``
is therefore documented without editing the docs; a re-export (the same object in a second
package) is documented once, where it is first, and listed in the second. The user guide
(``guide/*.md``) includes sections of the README (MyST ``{include}`` between two headings)
and renders the design notes of the modules' docstrings (``guide/certifiers/*.rst``,
``guide/shields/*.rst``).

Docstrings: classes and functions use numpy sections (napoleon; types are prose, rendered as
text); module docstrings are plain reStructuredText; the env classes' docstrings are Markdown,
as in Gymnasium (see ``_process_docstring_extra``).
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys

DOCS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(DOCS)
sys.path.insert(0, ROOT)  # the checkout's packages, also when they are not installed
os.environ.setdefault("MPLBACKEND", "Agg")

import sreach_gym  # noqa: E402

# -- Project ------------------------------------------------------------------------------------
project = "sreach-gym"
author = "sreach-gym contributors"
copyright = "sreach-gym contributors (BSD-3-Clause)"
release = version = sreach_gym.__version__

# -- General ------------------------------------------------------------------------------------
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",  # the numpy-style sections of the docstrings
    "sphinx.ext.mathjax",  # the ``.. math::`` blocks (the HTML only references MathJax's URL)
    "myst_parser",  # Markdown pages, and README fragments included into them
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
default_role = "code"  # `name` in a docstring is inline code, as in Markdown
pygments_style = "sphinx"

# -- autodoc / autosummary / napoleon -----------------------------------------------------------
autosummary_generate = False  # the pages are written below (_write_api_pages)
autodoc_default_options = {
    "members": True,
    "show-inheritance": True,
    # gymnasium's, SB3's and numpy's base classes keep their own docs: not repeated here
    "inherited-members": False,
}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
autoclass_content = "both"  # the class docstring and __init__'s
napoleon_google_docstring = False
napoleon_numpy_docstring = True
# Types are prose here ("(n,) array", "(lower, upper) of U when it is a box, else None"), so they
# are rendered as text, never as cross-references (which would look up "shape", "lower", ...).
napoleon_use_param = False
napoleon_use_rtype = False
napoleon_custom_sections = [("Attributes", "params_style")]

# -- MyST ---------------------------------------------------------------------------------------
myst_enable_extensions = ["colon_fence"]

# -- HTML ---------------------------------------------------------------------------------------
html_theme = "pydata_sphinx_theme"
html_title = f"sreach-gym {release}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "secondary_sidebar_items": ["page-toc"],
}
html_show_sourcelink = False
html_copy_source = False

# -- The API reference pages, from the packages' __all__ ----------------------------------------
#: The public packages (and modules) the reference covers, in the order of the layers
#: (README "Layers"), each with a one-line title.
API_PACKAGES = {
    "sreach_gym": "Models and Gymnasium environments",
    "sreach_gym.models": "Sets, random vectors, systems, tubes, problems",
    "sreach_gym.models.problems": "The dissertation's reach problems",
    "sreach_gym.envs": "The environments and ReachEnv",
    "safety_filters": "Certified safety filters: ShieldWrapper",
    "safety_filters.reach": "The certifier (point and set methods, forward reachability)",
    "safety_filters.shields": "The shields",
    "agents": "Training and evaluation (stable-baselines3)",
}

_KINDS = (
    ("Modules", "module"),
    ("Classes", "class"),
    ("Exceptions and warnings", "exception"),
    ("Functions", "function"),
    ("Data", "data"),
)


def _public_names(module) -> list[str]:
    names = getattr(module, "__all__", None)
    if names is None:  # a module without __all__: what it defines itself
        names = [n for n, v in vars(module).items()
                 if not n.startswith("_") and getattr(v, "__module__", None) == module.__name__
                 and (inspect.isclass(v) or inspect.isfunction(v))]
        names += [n for n, v in vars(module).items()
                  if inspect.ismodule(v) and f"{module.__name__}.{n}" in API_PACKAGES]
    return [n for n in names if not n.startswith("_")]


def _kind(value) -> str:
    if inspect.ismodule(value):
        return "module"
    if inspect.isclass(value):
        return "exception" if issubclass(value, BaseException) else "class"
    if callable(value):
        return "function"
    return "data"


#: id of each class/function already documented → its public name (first package wins)
_DOCUMENTED: dict[int, str] = {}
_DIRECTIVE = {"class": "autoclass", "exception": "autoexception", "function": "autofunction",
              "data": "autodata", "module": "automodule"}


def _object_page(package: str, member: str, kind: str) -> str:
    """The page of one public name (what an autosummary template would write, without
    autosummary's member scan, which costs seconds)."""
    full = f"{package}.{member}"
    lines = [full, "=" * len(full), ""]
    if kind == "module":
        lines += [f".. automodule:: {full}", ""]
    else:
        lines += [f".. currentmodule:: {package}", "", f".. {_DIRECTIVE[kind]}:: {member}"]
        if kind == "data":
            lines.append("   :no-value:")  # the value (when short) is added to the docstring
        lines.append("")
    return "\n".join(lines)


def _package_page(name: str, title: str) -> dict[str, str]:
    """The page of a public package and the pages of its public names (file → text)."""
    module = importlib.import_module(name)
    groups: dict[str, list[str]] = {kind: [] for _, kind in _KINDS}
    aliases: list[tuple[str, str, str]] = []  # (name, kind, where it is documented)
    for member in _public_names(module):
        value = getattr(module, member)
        kind = _kind(value)
        if kind == "module":
            if f"{name}.{member}" in API_PACKAGES:
                groups["module"].append(member)  # its own page (linked below)
                continue
        elif kind != "data":
            first = _DOCUMENTED.setdefault(id(value), f"{name}.{member}")
            if first != f"{name}.{member}":  # a re-export: documented once, where it is first
                aliases.append((member, kind, first))
                continue
        groups[kind].append(member)
    heading = f"``{name}`` — {title}"
    lines = [heading, "=" * len(heading), "", f".. automodule:: {name}", "   :no-members:", "",
             f".. currentmodule:: {name}", ""]
    pages: dict[str, str] = {}
    for label, kind in _KINDS:
        members = groups[kind]
        if not members:
            continue
        lines += [label, "-" * len(label), ""]
        if kind == "module" and all(f"{name}.{m}" in API_PACKAGES for m in members):
            lines += ["- :mod:`{0}` — {1}".format(f"{name}.{m}", API_PACKAGES[f"{name}.{m}"]) for m in members]
            lines.append("")
            continue
        lines += [".. autosummary::", "   :nosignatures:", ""]
        lines += [f"   {m}" for m in members]
        lines += ["", ".. toctree::", "   :hidden:", ""]
        lines += [f"   {name}.{m}" for m in members]
        lines.append("")
        for m in members:
            pages[f"{name}.{m}.rst"] = _object_page(name, m, kind)
    if aliases:
        label = "Also exported here"
        lines += [label, "-" * len(label), ""]
        for member, kind, first in aliases:
            directive = {"class": "class", "exception": "exception", "function": "function"}[kind]
            role = {"class": "class", "exception": "exc", "function": "func"}[kind]
            lines += [f".. py:{directive}:: {member}", "",
                      f"   The same object as :{role}:`{first}` (documented there).", ""]
    pages[f"{name}.rst"] = "\n".join(lines)
    return pages


def _write_if_changed(path: str, text: str) -> None:
    if os.path.exists(path):
        with open(path, encoding="utf-8") as fh:
            if fh.read() == text:
                return  # unchanged: Sphinx does not rebuild the page
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def _write_api_pages() -> None:
    out = os.path.join(DOCS, "api", "generated")
    os.makedirs(out, exist_ok=True)
    pages: dict[str, str] = {}
    for name, title in API_PACKAGES.items():
        pages.update(_package_page(name, title))
    for stale in set(os.listdir(out)) - set(pages):  # a name no longer public: no orphan page
        os.remove(os.path.join(out, stale))
    for filename, text in pages.items():
        _write_if_changed(os.path.join(out, filename), text)


_write_api_pages()


# -- Docstring processing -----------------------------------------------------------------------
import re  # noqa: E402

from docutils import utils as _docutils_utils  # noqa: E402
from sphinx.util.docutils import SphinxDirective  # noqa: E402

_MARKDOWN_HEADING = re.compile(r"^\s*## \S")


def _attribute_doc(package: str, name: str, value) -> list[str] | None:
    """The ``#:`` doc comment of a module-level constant, read in the module that defines it
    (a package that re-exports the constant has no comment of its own)."""
    from sphinx.pycode import ModuleAnalyzer

    top = package.split(".")[0]
    for modname, mod in sorted(sys.modules.items()):
        if mod is None or not (modname == top or modname.startswith(top + ".")):
            continue
        if getattr(mod, name, None) is not value:
            continue
        try:
            docs = ModuleAnalyzer.for_module(modname).find_attr_docs()
        except Exception:  # no source (compiled or built-in)
            continue
        if ("", name) in docs:
            return list(docs[("", name)])
    return None


def _process_docstring_extra(app, what, name, obj, options, lines):
    if what == "data":
        # A constant without a doc comment of its own would show its type's docstring
        # (dict's, str's): use the comment in the defining module, else nothing.
        package, _, short = name.rpartition(".")
        doc = _attribute_doc(package, short, obj)
        lines[:] = doc if doc is not None else []
        text = repr(obj)
        if len(text) <= 400 and " at 0x" not in text:
            lines += ["", "Value: ``" + text.replace("``", "` `") + "``", ""]
    elif what in ("class", "exception") and any(_MARKDOWN_HEADING.match(line) for line in lines):
        # The env classes follow Gymnasium's convention: Markdown docstrings (## sections,
        # tables, fenced code), rendered here as Markdown (MyST). The summary paragraph stays
        # reStructuredText (autosummary's tables read it).
        split = lines.index("") if "" in lines else len(lines)
        body = ["   " + line if line else "" for line in lines[split:]]
        lines[:] = lines[:split] + ["", ".. markdown-docstring::", ""] + body


class MarkdownDocstring(SphinxDirective):
    """``.. markdown-docstring::`` — its content is parsed as MyST Markdown; ``## X`` becomes a
    rubric (a docstring cannot hold sections) and ``:role:`x``` becomes ``{role}`x```."""

    has_content = True

    def run(self):
        from myst_parser.parsers.sphinx_ import MystParser

        text = "\n".join(self.content)
        text = re.sub(r"^(\s*)## (.+)$", r"\1```{rubric} \2\n\1```", text, flags=re.M)
        text = re.sub(r":((?:py:)?\w+):`", r"{\1}`", text)
        source, _ = self.get_source_info()
        document = _docutils_utils.new_document(source, self.state.document.settings)
        MystParser().parse(text, document)
        return list(document.children)


#: The packages of this project (docstrings inherited from anything else are not shown).
OWN_PACKAGES = ("sreach_gym", "safety_filters", "agents", "sreach_cli")
_RST_TITLE_UNDERLINE = re.compile(r"^\s*([-=~^\"'`])\1{2,}\s*$")
_SECTION_NAMES: set[str] = set()


def _numpy_section_names(app) -> set[str]:
    if not _SECTION_NAMES:
        from sphinx.ext.napoleon.docstring import NumpyDocstring

        _SECTION_NAMES.update(NumpyDocstring("", app.config, app, "function", "", None, None)._sections)
    return _SECTION_NAMES


def _resolve(name: str):
    """The object at the dotted public path ``name`` (a package, then attributes)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for part in parts[i:]:
            obj = getattr(obj, part)
        return obj
    raise ImportError(name)


def _inherited_from_elsewhere(what: str, name: str, obj) -> bool:
    """Whether a member's docstring is inherited from a class outside this project (a method
    of a gymnasium/SB3/torch base class that the subclass overrides without a docstring)."""
    if what not in ("method", "attribute", "property") or getattr(obj, "__doc__", None) is not None:
        return False
    owner_name, _, member = name.rpartition(".")
    try:
        owner = _resolve(owner_name)
    except (ImportError, AttributeError):
        return False
    if not inspect.isclass(owner):
        return False
    for base in owner.__mro__[1:]:
        attr = base.__dict__.get(member)
        if attr is not None and getattr(attr, "__doc__", None):
            return base.__module__.split(".")[0] not in OWN_PACKAGES
    return False


def _before_napoleon(app, what, name, obj, options, lines):
    """Runs napoleon's numpy sections on class and function docstrings only.

    Module docstrings are design notes in plain reStructuredText (their sections "Methods",
    "Speed", ... are titles, not numpy sections); constants and properties are prose. In a class
    or function docstring a title that is not a numpy section ("The belief shield: why ...")
    becomes a rubric, so that napoleon ends the section before it (a docstring cannot hold
    titles). Docstrings inherited from another project's class are dropped.
    """
    from sphinx.ext.napoleon import _process_docstring

    if _inherited_from_elsewhere(what, name, obj):
        lines[:] = []
        return
    if what in ("module", "data", "attribute", "property"):
        # prose (napoleon would read "text, shape (k, 2): more" as "type: description")
        return
    known = _numpy_section_names(app)
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        prev = out[-1] if out else ""
        if (line.strip() and not prev.strip() and _RST_TITLE_UNDERLINE.match(nxt)
                and line.strip().lower().rstrip(":") not in known):
            indent = line[: len(line) - len(line.lstrip())]
            out += ["", "", f"{indent}.. rubric:: {line.strip()}", ""]
            i += 2
            continue
        out.append(line)
        i += 1
    lines[:] = out
    _process_docstring(app, what, name, obj, options, lines)


def setup(app):
    from sphinx.ext.napoleon import _process_docstring

    for listener in list(app.events.listeners.get("autodoc-process-docstring", [])):
        if listener.handler is _process_docstring:  # replaced by _before_napoleon
            app.disconnect(listener.id)
    app.connect("autodoc-process-docstring", _before_napoleon, priority=500)
    app.add_directive("markdown-docstring", MarkdownDocstring)
    app.connect("autodoc-process-docstring", _process_docstring_extra, priority=600)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
