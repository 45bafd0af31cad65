"""The mcap package's ``Writer`` with one more call: a batch of one channel's message records, built at once.

``Writer.add_message`` takes one message; :meth:`BatchWriter.add_records` takes the records of many
(bench/pbencode.py builds them) and does per batch what ``add_message`` does per message: the records
into the open chunk, each one's entry in the chunk's message index, the chunk's and the file's
statistics. The chunk, its CRC, the index records and the summary are still the package's own code,
so the file is what ``add_message`` one by one would have written (tests/test_pbencode.py).

It reaches into the Writer's private state (the mcap package has no batch call); the tests read the
files back with the package's reader, with CRCs checked, so a release that moves that state fails them.
"""

from __future__ import annotations

import numpy as np
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer


class BatchWriter(Writer):
    def add_records(self, channel_id: int, data: bytes, starts: np.ndarray, log_times: np.ndarray) -> None:
        """``data``: Message records of ``channel_id`` back to back, the m-th at ``starts[m]``, logged at
        ``log_times[m]``. A chunk is closed where ``add_message`` would close it: after the first message
        that takes it past the writer's chunk size."""
        chunk = self._Writer__chunk_builder
        if chunk is None:
            raise ValueError("add_records needs a chunked writer")
        starts = np.asarray(starts, np.int64)
        log_times = np.asarray(log_times, np.int64)
        ends = np.append(starts[1:], len(data))
        first = 0
        while first < len(starts):
            # the first message after which the open chunk is past its size (add_message's test)
            over = int(np.searchsorted(ends[first:] - starts[first] + chunk.count, self._Writer__chunk_size,
                                       side="right"))
            last = min(first + over + 1, len(starts))
            self._add(chunk, channel_id, data[starts[first]:ends[last - 1]], starts[first:last] - starts[first],
                      log_times[first:last])
            self._Writer__maybe_finalize_chunk()
            first = last

    def _add(self, chunk, channel_id: int, data: bytes, starts: np.ndarray, log_times: np.ndarray) -> None:
        n = len(starts)
        stats = self._Writer__statistics
        first, last = int(log_times.min()), int(log_times.max())
        stats.message_start_time = first if stats.message_count == 0 else min(first, stats.message_start_time)
        stats.message_end_time = max(last, stats.message_end_time)
        stats.channel_message_counts[channel_id] += n
        stats.message_count += n
        chunk.message_start_time = first if chunk.num_messages == 0 else min(chunk.message_start_time, first)
        chunk.message_end_time = max(chunk.message_end_time, last)
        index = chunk.message_indices.get(channel_id)
        if not index:
            index = chunk.message_indices[channel_id] = _Index(channel_id=channel_id, records=[])
        index.records.extend(zip(log_times.tolist(), (starts + chunk.count).tolist()))
        chunk.num_messages += n
        chunk.record_writer.write(data)


class _Index(MessageIndex):
    """A chunk's message index of one channel, its entries written in one call (the package's writes two a message)."""

    def write(self, stream) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(np.array(self.records, "<u8").tobytes())
        stream.finish_record()
