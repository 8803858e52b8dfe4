"""A stage's worker process: ``python -m lerobot_safety.reproduce.worker REQUEST_JSON ERROR_FILE``.

Started by :meth:`lerobot_safety.reproduce.stages.Pipeline.run_in_worker`, never by hand. The request names a
:class:`~lerobot_safety.reproduce.stages.Rebuild` recipe (``target``, ``kwargs``), the stage to compute, the cache
key the parent process computed for it and the file digests of its inputs. The worker rebuilds the graph, adopts
the inputs (their files are checked against their checksums), refuses to run if its own key for the stage
differs from the parent's (the two processes would disagree about what the stage is), and runs the stage with
the pipeline's usual rules: it computes into ``.partial-<stage>`` and only a finished stage gets its manifest
and final name. On any error the traceback goes to ``ERROR_FILE`` (read by the parent) and the exit code is 1.
"""

from __future__ import annotations

import importlib
import json
import sys
import traceback
from pathlib import Path


def run_request(request: dict) -> None:
    from lerobot_safety.reproduce.stages import StageWorkerError

    module, _, function = request["target"].partition(":")
    pipeline, stages = getattr(importlib.import_module(module), function)(**request["kwargs"])
    by_name = {s.name: s for s in stages}
    if request["stage"] not in by_name:
        raise StageWorkerError(f"the rebuilt graph has no stage {request['stage']!r} (it has {sorted(by_name)})")
    stage = by_name[request["stage"]]
    pipeline.log = lambda message: None  # the parent process logs the stage
    for name, files_digest in request["inputs"].items():
        pipeline.adopt(name, files_digest)
    if pipeline.key(stage.name, stage.params, stage.inputs) != request["key"]:
        raise StageWorkerError(f"stage {stage.name!r} rebuilt in the worker has other parameters or inputs than in "
                               "the process that asked for it")
    pipeline.run(stage.name, stage.fn, stage.params, stage.inputs)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m lerobot_safety.reproduce.worker REQUEST_JSON ERROR_FILE", file=sys.stderr)
        return 2
    request, error_file = argv
    try:
        run_request(json.loads(request))
    except BaseException:  # noqa: BLE001  (everything goes back to the parent, which raises it)
        Path(error_file).write_text(traceback.format_exc())
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
