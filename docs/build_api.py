"""Build the API reference of kdiff from its docstrings (pdoc) into docs/api/.

``make docs`` runs ``python docs/build_api.py``; ``make test`` runs it with
``--strict``, where any warning pdoc raises (a docstring it cannot parse, a
type annotation it cannot resolve, a module that fails to import) is listed
and the build exits 1, so a broken docstring fails CI. Every module under
kdiff/ is documented (found with :func:`pkgutil.walk_packages`, so new modules
and subpackages are picked up), Google-style docstrings, with the maths
rendered by MathJax where a docstring writes it. docs/api/ is git-ignored.

Beside the reference, every page of docs/ (``docs/*.md``) is rendered to
``docs/api/<name>.html`` with pdoc's bundled Markdown renderer (markdown2),
and ``docs/api/pages.html`` links them all. Every relative link in README.md
and the pages (a file, optionally ``#anchor``) must point at a file that
exists, and an anchor into a Markdown file at one of its headings (GitHub's
anchors): a broken one is listed like a pdoc warning, so ``--strict`` fails.

Usage: ``python docs/build_api.py [--out docs/api] [--strict]``.
"""

from __future__ import annotations

import argparse
import html
import os
import pkgutil
import re
import sys
import typing
import warnings
from pathlib import Path

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# Document this checkout's kdiff, not whichever one is installed.
sys.path.insert(0, ROOT)


def modules() -> list[str]:
    """``kdiff`` and every submodule but ``kdiff.__main__``."""
    import importlib

    import kdiff

    names = ["kdiff"] + sorted(
        m.name
        for m in pkgutil.walk_packages(kdiff.__path__, "kdiff.")
        if m.name != "kdiff.__main__"
    )

    def walked_by_pdoc(name: str) -> bool:
        # pdoc documents the submodules of a package without ``__all__`` by
        # itself; naming them again would add each module twice.
        parent = name.rpartition(".")[0]
        return parent in names and not hasattr(
            importlib.import_module(parent), "__all__"
        )

    import pdoc.extract

    # pdoc also walks a package's submodules named in its ``__all__`` (a
    # face exporting a factory named like its module); pass each module once.
    kept, covered = [], set()
    for name in names:
        if walked_by_pdoc(name) or name in covered:
            continue
        kept.append(name)
        covered.update(pdoc.extract.walk_specs([name]))
    return kept


def _resolve_namedtuple_annotations(names) -> None:
    # typing.NamedTuple builds __new__ in the collections module, so with
    # postponed annotations (PEP 563) pdoc evaluates its field annotations
    # there and cannot find the names the defining module imported. Resolve
    # them in the defining module instead; an unresolvable one stays a string
    # and pdoc still warns about it.
    import importlib

    for name in names:
        module = importlib.import_module(name)
        for obj in vars(module).values():
            if not (
                isinstance(obj, type)
                and issubclass(obj, tuple)
                and hasattr(obj, "_fields")
                and obj.__module__ == name
            ):
                continue
            hints = {}
            for field, annotation in obj.__annotations__.items():
                # One field at a time: a name that cannot be resolved (or one
                # whose own forward references cannot, like optax.OptState)
                # must not leave the others unresolved.
                try:
                    hints[field] = typing.get_type_hints(
                        _one_field(field, annotation), vars(module)
                    )[field]
                except Exception:  # noqa: BLE001 - fall back to the text
                    try:
                        hints[field] = eval(annotation, vars(module))  # noqa: S307
                    except Exception:  # noqa: BLE001 - leave it to pdoc
                        hints[field] = annotation
            obj.__new__.__annotations__ = {**hints, "return": obj}


def _one_field(field: str, annotation):
    holder = type("_Field", (), {"__annotations__": {field: annotation}})
    return holder


def build(out: str) -> list[str]:
    """Render the reference into ``out``; returns pdoc's warnings as text."""
    import pdoc
    import pdoc.render

    # kdiff sets XLA_FLAGS on import; showing it is not a leak.
    os.environ.setdefault("PDOC_DISPLAY_ENV_VARS", "1")
    import pdoc.extract

    names = modules()
    _resolve_namedtuple_annotations(pdoc.extract.walk_specs(names))
    pdoc.render.configure(docformat="google", math=True, search=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pdoc.pdoc(*names, output_directory=Path(out))
    return [
        f"{w.category.__name__}: {w.message}"
        for w in caught
        if "pdoc" in (w.filename or "") or issubclass(w.category, UserWarning)
    ]


# A Markdown link or image: [text](target) or ![alt](target "title").
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.IGNORECASE)  # http:, mailto:


def prose_lines(text: str) -> list[str]:
    """The lines of Markdown ``text`` outside fenced code blocks."""
    kept, fence = [], None
    for line in text.splitlines():
        stripped = line.lstrip()
        if fence is None and stripped.startswith(("```", "~~~")):
            fence = stripped[:3]
        elif fence is not None and stripped.startswith(fence):
            fence = None
        elif fence is None:
            kept.append(line)
    return kept


def headings(text: str) -> list[str]:
    """The ATX headings (``# ...``) of Markdown ``text``, without the hashes."""
    found = []
    for line in prose_lines(text):
        match = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            found.append(match.group(1))
    return found


def github_anchors(text: str) -> set[str]:
    """The anchors GitHub gives the headings of ``text`` (``#my-heading``)."""
    anchors, seen = set(), {}
    for heading in headings(text):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


def relative_links(text: str) -> list[str]:
    """Every relative link target of Markdown ``text`` (no URL, no ``#`` only)."""
    targets = []
    for line in prose_lines(text):
        for match in _LINK.finditer(re.sub(r"`[^`]*`", "", line)):
            target = match.group(1)
            if not _EXTERNAL.match(target) and not target.startswith("#"):
                targets.append(target)
    return targets


def broken_links(paths) -> list[str]:
    """``file: target`` for each relative link of ``paths`` that leads nowhere."""
    broken = []
    for path in map(Path, paths):
        shown = os.path.relpath(path, ROOT) if path.is_relative_to(ROOT) else path
        for target in relative_links(path.read_text()):
            name, _, anchor = target.partition("#")
            dest = (path.parent / name).resolve()
            if not dest.exists():
                broken.append(f"{shown}: {target} (no such file)")
            elif anchor and dest.suffix == ".md":
                if anchor not in github_anchors(dest.read_text()):
                    broken.append(f"{shown}: {target} (no heading)")
    return broken


def pages() -> list[Path]:
    """The Markdown pages of docs/, sorted by name."""
    return sorted(Path(HERE).glob("*.md"))


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>body{{max-width:52rem;margin:2rem auto;padding:0 1rem;font-family:
system-ui,sans-serif;line-height:1.5}}pre,code{{background:#f4f4f4}}
pre{{padding:.5rem;overflow-x:auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:.2rem .4rem;vertical-align:top}}</style>
</head><body>
<nav><a href="pages.html">docs</a> &middot; <a href="index.html">API
reference</a></nav>
{body}
</body></html>
"""


def _html_link(match: re.Match) -> str:
    # A page's links, made right from docs/api/: another page's .md becomes
    # its .html beside it; anything else relative is one folder further up.
    quote, target = match.group(1), match.group(2)
    if _EXTERNAL.match(target) or target.startswith("#"):
        return match.group(0)
    name, sep, anchor = target.partition("#")
    if "/" not in name and name.endswith(".md"):
        name = name[: -len(".md")] + ".html"
    else:
        name = "../" + name
    return f"href={quote}{name}{sep}{anchor}{quote}"


def render_pages(out: str) -> list[str]:
    """Render each docs/*.md to ``out/<name>.html`` and ``out/pages.html``."""
    import markdown2
    import pdoc.render_helpers

    os.makedirs(out, exist_ok=True)
    extras = dict(pdoc.render_helpers.markdown_extensions)
    extras.pop("link-patterns", None)  # needs patterns; plain links suffice
    written, items = [], []
    for page in pages():
        text = page.read_text()
        title = (headings(text) or [page.stem])[0]
        body = str(markdown2.markdown(text, extras=extras))
        body = re.sub(r"""href=(["'])([^"']*)\1""", _html_link, body)
        target = os.path.join(out, page.stem + ".html")
        with open(target, "w") as fh:
            fh.write(_PAGE.format(title=html.escape(title), body=body))
        written.append(target)
        items.append(
            f'<li><a href="{page.stem}.html">{html.escape(title)}</a>'
            f" ({page.name})</li>"
        )
    index = (
        "<h1>kdiff documentation</h1>\n<ul>\n"
        + "\n".join(items)
        + '\n<li><a href="index.html">API reference</a></li>\n</ul>'
    )
    with open(os.path.join(out, "pages.html"), "w") as fh:
        fh.write(_PAGE.format(title="kdiff documentation", body=index))
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(HERE, "api"))
    parser.add_argument("--strict", action="store_true", help="warnings fail")
    args = parser.parse_args(argv)
    problems = build(args.out)
    written = render_pages(args.out)
    readme = Path(ROOT) / "README.md"
    problems += [f"broken link: {b}" for b in broken_links([readme, *pages()])]
    for line in problems:
        print(f"docs: {line}", file=sys.stderr)
    print(
        f"docs: wrote {args.out}/index.html and {len(written)} pages "
        f"({args.out}/pages.html) ({len(problems)} warnings)"
    )
    return 1 if args.strict and problems else 0


if __name__ == "__main__":
    sys.exit(main())
