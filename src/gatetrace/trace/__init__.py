"""Priority traces: the Parquet trace schema, its reader and writer, synthetic traces, rollouts."""

from gatetrace.trace.schema import SCHEMA_VERSION, TraceMeta, Traces, read_traces, write_traces

__all__ = ["SCHEMA_VERSION", "TraceMeta", "Traces", "read_traces", "write_traces"]
