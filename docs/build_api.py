"""Build the API reference of kdiff from its docstrings (pdoc) into docs/api/.

``make docs`` runs ``python docs/build_api.py``; ``make test`` runs it with
``--strict``, where any warning pdoc raises (a docstring it cannot parse, a
type annotation it cannot resolve, a module that fails to import) is listed
and the build exits 1, so a broken docstring fails CI. Every module under
kdiff/ is documented (found with :func:`pkgutil.walk_packages`, so new modules
and subpackages are picked up), Google-style docstrings, with the maths
rendered by MathJax where a docstring writes it. docs/api/ is git-ignored.

Usage: ``python docs/build_api.py [--out docs/api] [--strict]``.
"""

from __future__ import annotations

import argparse
import os
import pkgutil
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(HERE, "api"))
    parser.add_argument("--strict", action="store_true", help="warnings fail")
    args = parser.parse_args(argv)
    problems = build(args.out)
    for line in problems:
        print(f"docs: {line}", file=sys.stderr)
    print(f"docs: wrote {args.out}/index.html ({len(problems)} warnings)")
    return 1 if args.strict and problems else 0


if __name__ == "__main__":
    sys.exit(main())
