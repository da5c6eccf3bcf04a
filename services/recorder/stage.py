"""The recorder service: subscribes to ``keyservo/<rig>/**`` and writes MCAP.

Zenoh's callback only queues ``(key, payload, time)``; a writer thread appends to the file, so
a slow disk never stalls delivery. The file is finished on SIGINT/SIGTERM; after SIGKILL the
chunks already written stay readable (``common.mcap_io.read_messages`` stops at a torn end).
"""

from __future__ import annotations

import json
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

from common import keys
from common.mcap_io import McapRecorder
from common.service import Service
from common.settings import SettingsError


@dataclass
class RecorderSettings:
    out: str = "session.mcap"
    metadata: str = "{}"        # JSON object of strings, stored as the "keyservo.run" metadata record
    chunk_size: int = 1 << 20

    def __post_init__(self) -> None:
        try:
            meta = json.loads(self.metadata)
        except json.JSONDecodeError as exc:
            raise SettingsError(f"--metadata must be a JSON object: {exc}") from None
        if not isinstance(meta, dict):
            raise SettingsError("--metadata must be a JSON object")

    def metadata_dict(self) -> dict[str, str]:
        return {k: v if isinstance(v, str) else json.dumps(v) for k, v in json.loads(self.metadata).items()}


class RecorderStage:
    def __init__(self, settings: RecorderSettings) -> None:
        self.settings = settings
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue()
        self.written = 0

    def _write_all(self, rec: McapRecorder) -> None:
        while (item := self._queue.get()) is not None:
            topic, payload, t_ns = item
            rec.write(topic, payload, t_ns)
            self.written += 1

    def run(self, service: Service) -> None:
        meta = {"rig": service.rig, **self.settings.metadata_dict()}
        Path(self.settings.out).parent.mkdir(parents=True, exist_ok=True)
        with McapRecorder(self.settings.out, metadata=meta, chunk_size=self.settings.chunk_size) as rec:
            writer = threading.Thread(target=self._write_all, args=(rec,), name="mcap-writer")
            writer.start()
            service.subscribe_raw(keys.all_streams(service.rig), lambda k, p, t: self._queue.put((k, p, t)))
            try:
                service.run()
            finally:
                self._queue.put(None)
                writer.join()
        service.log.info("wrote %d messages to %s", self.written, self.settings.out)
