"""Build the Blender extension zip of the DMG In-between add-on.

    python clients/blender/build.py                      # dist/dmg_inbetween-<version>.zip
    python clients/blender/build.py --platform linux-x64 # one platform's wheels only

Stages ``clients/blender/dmg_inbetween/`` into ``build/blender/dmg_inbetween/``, vendors the
generated wire stubs (``dmg/v1/dmg_pb2.py``, ``dmg_pb2_grpc.py``, imports made relative) into
its ``_vendor/`` (the only copy is the generated one: nothing is maintained twice), downloads
the wheels Blender's Python 3.11 needs (grpcio, protobuf, grpcio-health-checking) for each
platform with ``pip download --only-binary=:all:`` into a cache, lists them in the staged
manifest's ``wheels`` and builds the zip with Blender's own extension builder (which validates
the manifest): the ``blender_ext.py`` that ships with ``bpy`` when it is importable, else
``blender --command extension build`` from ``$BLENDER`` or the PATH.

The wheel versions are the ones this environment runs (the versions the stubs were generated
for and the tests use), so the add-on talks to the server with the same gRPC and protobuf.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("build")

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SOURCE = HERE / "dmg_inbetween"
STUBS = (REPO / "dmg" / "v1" / "dmg_pb2.py", REPO / "dmg" / "v1" / "dmg_pb2_grpc.py")
PACKAGES = ("grpcio", "protobuf", "grpcio-health-checking")
# Blender platform -> pip platform tags (manylinux aliases spelt out: pip does not expand them).
PLATFORMS: dict[str, list[str]] = {
    "linux-x64": ["manylinux2014_x86_64", "manylinux_2_17_x86_64", "manylinux_2_28_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_11_0_arm64", "macosx_11_0_universal2", "macosx_10_9_universal2"],
    "macos-x64": ["macosx_10_9_x86_64", "macosx_11_0_universal2", "macosx_10_9_universal2"],
}
MANIFEST_MARK = "# BUILD:"


def _cache_dir() -> Path:
    base = os.environ.get("DMG_CACHE") or os.path.join(Path.home(), ".cache", "dmg")
    return Path(base) / "blender-wheels"


def stage(dest: Path) -> Path:
    """Copy the add-on into ``dest/dmg_inbetween`` with the stubs vendored; returns it."""
    out = dest / "dmg_inbetween"
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(SOURCE, out, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    vendor = out / "_vendor"
    vendor.mkdir()
    (vendor / "__init__.py").write_text('"""Generated wire stubs, copied from dmg/v1 by '
                                        'clients/blender/build.py."""\n')
    for stub in STUBS:
        text = stub.read_text()
        # protoc writes absolute imports of the proto package; inside the add-on it is ours.
        text = re.sub(r"^from dmg\.v1 import ", "from . import ", text, flags=re.M)
        (vendor / stub.name).write_text(text)
    return out


def download_wheels(platforms: list[str], cache: Path) -> list[Path]:
    """The wheels of :data:`PACKAGES` (this environment's versions) for ``platforms``."""
    pins = [f"{p}=={importlib.metadata.version(p)}" for p in PACKAGES]
    wheels: dict[str, Path] = {}  # by file name: a universal or pure wheel serves many
    for plat in platforms:
        folder = cache / plat
        folder.mkdir(parents=True, exist_ok=True)
        tags = [a for t in PLATFORMS[plat] for a in ("--platform", t)]
        cmd = [sys.executable, "-m", "pip", "download", "-q", "--only-binary=:all:",
               "--no-deps", "--python-version", "3.11", *tags, "-d", str(folder), *pins]
        log.info("wheels for %s: %s", plat, " ".join(pins))
        subprocess.run(cmd, check=True)
        for pin in pins:
            name, version = pin.split("==")
            stem = name.replace("-", "_")
            found = sorted(folder.glob(f"{stem}-{version}-*.whl"))
            if not found:
                raise SystemExit(f"no {pin} wheel for {plat} in {folder}")
            wheels.setdefault(found[-1].name, found[-1])
    return [wheels[n] for n in sorted(wheels)]


def write_manifest(staged: Path, platforms: list[str], wheels: list[Path]) -> None:
    manifest = staged / "blender_manifest.toml"
    lines = manifest.read_text().splitlines()
    listed = ", ".join(f'"./wheels/{w.name}"' for w in wheels)
    plats = ", ".join(f'"{p}"' for p in platforms)
    new = [f"platforms = [{plats}]\nwheels = [{listed}]" if ln.startswith(MANIFEST_MARK)
           else ln for ln in lines]
    manifest.write_text("\n".join(new) + "\n")
    (staged / "wheels").mkdir(exist_ok=True)
    for w in wheels:
        shutil.copy2(w, staged / "wheels" / w.name)


def blender_ext_command() -> list[str]:
    """How to run Blender's extension tool: ``[python, blender_ext.py]`` or ``[blender,
    --command, extension]``."""
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.origin:
        for tool in Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/"
                                                  "blender_ext.py"):
            return [sys.executable, str(tool)]
    blender = os.environ.get("BLENDER") or shutil.which("blender")
    if blender:
        return [blender, "--factory-startup", "--command", "extension"]
    raise SystemExit("Blender's extension builder not found: install bpy (pip install bpy) "
                     "or put blender on the PATH (or set $BLENDER)")


def build(out_dir: Path, platforms: list[str], work: Path | None = None,
          cache: Path | None = None) -> Path:
    """Stage, bundle wheels and build the zip into ``out_dir``; returns its path."""
    work = work or REPO / "build" / "blender"
    staged = stage(work)
    wheels = download_wheels(platforms, cache or _cache_dir())
    write_manifest(staged, platforms, wheels)
    version = re.search(r'^version = "([^"]+)"', (staged / "blender_manifest.toml").read_text(),
                        re.M)
    assert version is not None
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"dmg_inbetween-{version.group(1)}.zip"
    subprocess.run([*blender_ext_command(), "build", "--source-dir", str(staged),
                    "--output-filepath", str(target)], check=True)
    return target


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=REPO / "dist", help="output folder (dist/)")
    p.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                   help="bundle wheels for this platform (repeatable; default all)")
    p.add_argument("--work", type=Path, default=None, help="staging folder (build/blender/)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    zip_path = build(args.out, args.platform or list(PLATFORMS), args.work)
    print(zip_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
