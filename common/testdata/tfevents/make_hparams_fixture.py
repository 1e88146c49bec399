"""Writes `events.out.tfevents.1797000000.metastep.hparams` from `hparams.json` with
TensorBoard's own classes: the hparams plugin's session start and end summaries
(`summary_v2.hparams_pb` and the `SessionEndInfo` that `summary.session_end_pb` builds),
in `Event` protobufs framed by TensorBoard's `RecordWriter`.

Run with TensorBoard 2.21 installed (`pip install tensorboard==2.21.0`), under
`PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION=python`: the hyperparameters are a protobuf map,
and only deterministic serialization (which sorts a map by key) gives the same bytes on
every run; the default C implementation orders a map by a hash seeded per process.
"""

import json
import os

from tensorboard.compat.proto import event_pb2
from tensorboard.plugins.hparams import api_pb2, metadata, plugin_data_pb2, summary_v2
from tensorboard.summary.writer.record_writer import RecordWriter

here = os.path.dirname(os.path.abspath(__file__))
spec = json.load(open(os.path.join(here, "hparams.json"), encoding="utf-8"))
start, end = spec["start"], spec["end"]
statuses = {"success": api_pb2.STATUS_SUCCESS, "failure": api_pb2.STATUS_FAILURE}

events = [
    event_pb2.Event(wall_time=spec["file_version_wall_time"], file_version="brain.Event:2"),
    event_pb2.Event(
        wall_time=start["wall_time"],
        summary=summary_v2.hparams_pb(
            start["hparams"],
            trial_id=start["group_name"],
            start_time_secs=start["start_time_secs"],
        ),
    ),
    event_pb2.Event(
        wall_time=end["wall_time"],
        summary=summary_v2._summary_pb(
            metadata.SESSION_END_INFO_TAG,
            plugin_data_pb2.HParamsPluginData(
                session_end_info=plugin_data_pb2.SessionEndInfo(
                    status=statuses[end["status"]], end_time_secs=end["end_time_secs"]
                )
            ),
        ),
    ),
]
with open(os.path.join(here, "events.out.tfevents.1797000000.metastep.hparams"), "wb") as f:
    w = RecordWriter(f)
    for e in events:
        w.write(e.SerializeToString(deterministic=True))
