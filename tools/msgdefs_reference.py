"""Write `evproc/io/msgdefs/reference/`:
- `ros{1,2}/`: the definitions (with their dependencies) of the standard types the fast codecs of
  `evproc.io.std_codecs` assume, generated from rosbags' ROS 1 Noetic and ROS 2 Humble stores (with
  evproc's bundled types where a store lacks one: ROS 1 `TFMessage`), and `ros{1,2}.json`, their
  parse (what the reader loads): the reader compares a log's definitions with these instead of
  importing a whole store (55-65 ms);
- `known.json`: the parse of the bundled `msgdefs/*.msg` (`bundled`), and of the definitions
  evproc's writers embed (`ros1msg`, `ros2msg`: per text, by `typestore.definition_key`, the types
  it defines), so that opening a log evproc wrote parses none (~12 ms).
`tests/io/test_typestore.py` fails when they no longer equal the stores or rosbags' parse (after a
rosbags update): then run `python tools/msgdefs_reference.py` again.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rosbags.typesys import get_typestore

from evproc.io.std_codecs import REFERENCE_TYPES
from evproc.io.typestore import (
    ROS1_STORE,
    ROS2_STORE,
    _parse_folder,
    add_missing,
    bundled_folder,
    definition_key,
    fielddefs_to_json,
    generated_definitions,
    parse_definition,
)

OUT = Path(__file__).resolve().parents[1] / "evproc" / "io" / "msgdefs" / "reference"


def main() -> None:
    bundled = _parse_folder(bundled_folder())
    known: dict[str, Any] = {"bundled": fielddefs_to_json(bundled)}
    for version, store in ((1, ROS1_STORE), (2, ROS2_STORE)):
        typestore = get_typestore(store)
        add_missing(typestore, bundled)  # tf2_msgs/TFMessage, missing from the ROS 1 store
        folder = OUT / f"ros{version}"
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("*.msg"):
            old.unlink()
        for msgtype in REFERENCE_TYPES:
            text, _md5 = typestore.generate_msgdef(msgtype, ros_version=version)
            pkg, _msg, name = msgtype.split("/")
            (folder / f"{pkg}__{name}.msg").write_text(text)
            print(f"wrote {folder / f'{pkg}__{name}.msg'}")
        parsed = OUT / f"ros{version}.json"
        parsed.write_text(json.dumps(fielddefs_to_json(_parse_folder(folder)), indent=1) + "\n")
        print(f"wrote {parsed}")
        types: dict[str, Any] = {}
        texts: dict[str, list[str]] = {}
        for msgtype, text in generated_definitions(typestore, version).items():
            defs = parse_definition(msgtype, text, f"ros{version}msg")
            for name, d in defs.items():
                if types.setdefault(name, d) != d:
                    raise SystemExit(f"{name}: two definitions in the ROS {version} store's texts")
            texts[definition_key(msgtype, text)] = sorted(defs)
        known[f"ros{version}msg"] = {"types": fielddefs_to_json(types), "texts": dict(sorted(texts.items()))}
    path = OUT / "known.json"
    path.write_text(json.dumps(known, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
