"""rosbag2 MCAP bags whose chunks carry CRC-32 checksums.

rosbags' own MCAP storage writes every chunk with CRC 0 ("not computed"), so a flipped byte or a
block of garbage inside a bag goes unnoticed and frames come out with wrong colour and depth. Here
the chunks are written by the ``mcap`` package's writer, which stores the CRC-32 of every chunk's
uncompressed records (and of the summary section), while rosbags' :class:`Writer` still does
everything rosbag2 needs: connections, QoS, type hashes, ``metadata.yaml`` and the ``rosbag2``
metadata record inside the file. rosbags' reader checks non-zero chunk CRCs, so a damaged chunk
then fails to read (see :func:`nr_reloc.bags.reader.checked_messages`).

Layout of the file: profile ``ros2``, schemas ``ros2msg`` / ``ros2idl`` as rosbags generates them,
channels with ``offered_qos_profiles`` metadata, uncompressed 1 MiB chunks (as ``ros2 bag record``
writes by default), message and chunk indexes and statistics.
"""

from __future__ import annotations

from pathlib import Path

import nr_reloc


class CrcMcapStorage:
    """A rosbags storage writer (the ``StorageWriter`` protocol) backed by ``mcap.writer.Writer``."""

    def __init__(self, path: Path, compression) -> None:
        from mcap.writer import CompressionType, Writer as McapWriter

        self.path = path / f"{path.name}.mcap"
        self._file = self.path.open("xb")
        self._writer = McapWriter(self._file, compression=CompressionType.NONE, enable_crcs=True)
        self._writer.start(profile="ros2", library=f"nr_reloc-{nr_reloc.__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, int] = {}

    def add_msgtype(self, connection) -> None:
        from rosbags.interfaces import MessageDefinitionFormat

        fmt = "ros2msg" if connection.msgdef.format == MessageDefinitionFormat.MSG else "ros2idl"
        self._schemas[connection.msgtype] = self._writer.register_schema(
            connection.msgtype, fmt, connection.msgdef.data.encode())

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        self._channels[connection.id] = self._writer.register_channel(
            connection.topic, connection.ext.serialization_format, self._schemas[connection.msgtype],
            {"offered_qos_profiles": offered_qos_profiles})

    def write(self, connection, timestamp: int, data) -> None:
        self._writer.add_message(self._channels[connection.id], log_time=timestamp, data=bytes(data),
                                 publish_time=timestamp)

    def close(self, version: int, metadata: str) -> None:
        # The last chunk first: metadata records are written straight to the file, and rosbag2 keeps
        # its record after the data (where a reader of the chunks never looks).
        self._writer.flush()
        self._writer.add_metadata("rosbag2", {"serialized_metadata": metadata})
        self._writer.finish()
        self._file.close()

    def abort(self) -> None:
        self._file.close()


def bag_writer(path: str | Path):
    """A rosbags ``Writer`` for a rosbag2 (format version 9) MCAP bag at ``path`` with chunk CRCs."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    class _Writer(Writer):
        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: CrcMcapStorage}

    return _Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)


def locate_damage(bag_dir: str | Path) -> str | None:
    """Where a bag's MCAP files are damaged, in words: the first chunk whose CRC or records do not
    check, with its byte offset, the position of its first message in the file's message stream and
    its log-time range; None when every chunk checks (or the files have no chunk index to go by).

    Only called after a read failed: it reads every chunk once.
    """
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    from mcap.data_stream import ReadDataStream

    for f in sorted(Path(bag_dir).glob("*.mcap")):
        try:
            with f.open("rb") as fh:
                summary = make_reader(fh).get_summary()
                if summary is None:
                    return f"{f.name} has no readable summary section (truncated?)"
                before = 0
                for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                    where = (f"{f.name}: the chunk at byte {ci.chunk_start_offset} (messages from position {before}, "
                             f"log times {ci.message_start_time}-{ci.message_end_time} ns)")
                    try:
                        fh.seek(ci.chunk_start_offset + 1 + 8)
                        records = breakup_chunk(Chunk.read(ReadDataStream(fh)), validate_crc=True)
                    except Exception as e:
                        return f"{where} is damaged ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                    before += sum(isinstance(r, Message) for r in records)
        except Exception as e:
            return f"{f.name} cannot be read ({type(e).__name__}: {e})"
    return None
