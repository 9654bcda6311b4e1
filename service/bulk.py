"""Statements over many rows or values: one statement, one text, whatever their number.

The intake and the audit chainer write a batch's rows per table at once. Sent as an executemany, psycopg
pipelines one statement per row, and PostgreSQL's cost per statement (bind, executor start and end) is paid per
row; as a multi-row ``VALUES`` list, the statement's text grows with the batch, so psycopg re-parses its
parameter markers on every call (2 ms for a batch of jobs) and PostgreSQL prepares a plan per length; bound as one
array per column, psycopg quotes every element of a text array in Python (a batch's JSON bodies cost more than
the executemany). On PostgreSQL these helpers bind the rows as one JSON document instead::

    INSERT INTO t (c_1, …, c_k) SELECT r.c_1, …, r.c_k
      FROM json_populate_recordset(NULL::t, CAST(:rows AS JSON)) WITH ORDINALITY AS r ORDER BY r.ordinality

one statement whose text, prepared plan and SQLAlchemy compilation are the same for every batch size, one string
parameter (serialised by the C JSON encoder), and PostgreSQL converts each field to its column's type. The same
recordset serves an ``UPDATE … FROM`` (:func:`recordset`), and several tables' inserts go in one statement
(:func:`insert_tables`: each but the last a data-modifying CTE; a batch's three inserts cost 1.5–2.4 ms of client
CPU as three statements, 0.7–1.1 ms as one). Values are serialised as the columns bind them: a
type decorator's own conversion first (a UTC timestamp), then ISO 8601 for a timestamp column (a timestamp inside
a JSON value is refused, as the JSON column refuses it); Python-side column defaults are filled per row, as
Core's executemany does; rows naming different or unknown columns are refused. One difference from a Core
INSERT: a JSON column given ``None`` holds SQL NULL, not JSON ``null`` (both read back as ``None``). On SQLite
(the embedded default, in process) the plain executemany is kept.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from sqlalchemy import (
    ARRAY,
    JSON,
    Column,
    ColumnElement,
    Connection,
    DateTime,
    Dialect,
    Insert,
    Select,
    Table,
    TableValuedAlias,
    Text,
    TypeDecorator,
    UpdateBase,
    any_,
    bindparam,
    cast,
    func,
    insert,
    literal_column,
    select,
)
from sqlalchemy.orm import Session

from service.db import dialect_of

__all__ = ["Then", "in_list", "insert_rows", "insert_tables", "recordset", "recordset_json", "recordset_rows",
           "with_defaults"]


def in_list(column: ColumnElement[Any], name: str, *, postgresql: bool) -> ColumnElement[bool]:
    """``column IN :name``, the list bound at execution.

    On PostgreSQL ``column = ANY(:name)``: one array parameter, so the statement's text, and the plan PostgreSQL
    prepares for it, is one for every list length. An expanding IN sends one parameter per element instead: a new
    statement per length, and a list the server cannot hash, so a scan compares each row it reads with every
    element (a batch's keyed-hash lookup in a small table cost 5 ms that way, 0.2 ms as an array).
    """
    if postgresql:
        return column == any_(bindparam(name, type_=ARRAY(column.type)))
    return column.in_(bindparam(name, expanding=True))


def recordset(table: Table, name: str, param: str = "rows") -> TableValuedAlias:
    """``json_populate_recordset(NULL::table, :param) WITH ORDINALITY AS name``: one row of ``table``'s type per
    element of the JSON array ``:param`` (bind it with :func:`recordset_json`), numbered by ``ordinality``."""
    rows = func.json_populate_recordset(literal_column(f"NULL::{table.name}"), cast(bindparam(param, type_=Text), JSON))
    return rows.table_valued(*(c.name for c in table.columns), with_ordinality="ordinality", name=name)


@functools.cache
def recordset_rows(table: Table, names: tuple[str, ...], param: str = "rows", name: str = "bound") -> Select[Any]:
    """The columns ``names`` of the rows bound as ``:param``, in the order given; built once per table, column
    list and parameter. ``insert(table).from_select(names, recordset_rows(table, names))`` inserts them."""
    rows = recordset(table, name, param)
    # ORDER BY ordinality: a serial key (the outbox's position) numbers the rows in the order given.
    return select(*(rows.c[n] for n in names)).order_by(rows.c.ordinality)


@functools.cache
def _recordset_insert(table: Table, names: tuple[str, ...], param: str = "rows", name: str = "bound") -> Insert:
    return insert(table).from_select(list(names), recordset_rows(table, names, param, name))


@functools.cache
def _recordset_inserts(spec: tuple[tuple[Table, tuple[str, ...]], ...], then: UpdateBase | None = None) -> UpdateBase:
    """One statement inserting into each table of ``spec`` the columns named, from ``:rows_0``, ``:rows_1``, …:
    every insert but the last as a data-modifying CTE — or every insert a CTE of ``then``."""
    inserts = [_recordset_insert(table, names, f"rows_{i}", f"bound_{i}") for i, (table, names) in enumerate(spec)]
    main = inserts.pop() if then is None else then
    return main.add_cte(*(ins.cte(f"written_{i}") for i, ins in enumerate(inserts)))


@functools.cache
def _converters(table: Table, names: tuple[str, ...], dialect: Dialect) -> tuple[tuple[str, Callable[[Any], Any]], ...]:
    """Per column that needs it, how its value becomes a JSON value: a type decorator's own conversion, then ISO
    8601 for a timestamp. Only column values are converted: a timestamp inside a JSON value is refused by the
    encoder, as the JSON column would refuse it."""
    out = []
    for name in names:
        column_type = table.c[name].type
        decorate = column_type.process_bind_param if isinstance(column_type, TypeDecorator) else None
        timestamp = isinstance(getattr(column_type, "impl", column_type), DateTime)
        if decorate is not None or timestamp:
            out.append((name, functools.partial(_convert, decorate, dialect, timestamp)))
    return tuple(out)


def _convert(decorate: Callable[[Any, Dialect], Any] | None, dialect: Dialect, timestamp: bool, value: Any) -> Any:
    if decorate is not None:
        value = decorate(value, dialect)
    return value.isoformat() if timestamp and value is not None else value


def recordset_json(table: Table, rows: Sequence[Mapping[str, Any]], dialect: Dialect) -> str:
    """The JSON array of ``rows`` (each a mapping of column name to value) for :func:`recordset`."""
    converters = _converters(table, tuple(rows[0]), dialect)
    if converters:
        rows = [{**r, **{n: convert(r[n]) for n, convert in converters}} for r in rows]
    return json.dumps(rows, ensure_ascii=False)


@functools.cache
def _columns_for(table: Table, given: frozenset[str]) -> tuple[tuple[str, ...], tuple[Column[Any], ...]]:
    """The columns an insert of rows naming ``given`` writes (in table order), and those of them filled from their
    Python-side default. Cached: comparing Column objects builds SQL expressions."""
    unknown = given - set(table.c.keys())
    if unknown:
        raise ValueError(f"{table.name} has no columns {sorted(unknown)}")
    defaults = tuple(c for c in table.columns if c.name not in given and c.default is not None)
    return tuple(c.name for c in table.columns if c.name in given or c.default is not None), defaults


def with_defaults(table: Table, rows: Sequence[Mapping[str, Any]]) -> tuple[tuple[str, ...], list[dict[str, Any]]]:
    """The columns ``rows`` give values for, and the rows with the Python-side defaults of the other columns filled
    in (scalars as they are, callables once per row, as Core's executemany does). Every row must name the same
    columns, all of them the table's."""
    given = frozenset(rows[0])
    if any(r.keys() != given for r in rows):
        raise ValueError(f"rows for {table.name} name different columns")
    names, defaults = _columns_for(table, given)
    out = []
    for row in rows:
        full = dict(row)
        for c in defaults:
            full[c.name] = c.default.arg(None) if c.default.is_callable else c.default.arg  # type: ignore[union-attr]
        out.append(full)
    return names, out


Then = tuple[UpdateBase, Any]
"""A statement (built once: it keys a cache) and its parameters, for :func:`insert_tables` to run after the inserts."""


def insert_tables(db: Session | Connection, writes: Sequence[tuple[Table, Sequence[Mapping[str, Any]]]],
                  then: Then | None = None) -> None:
    """:func:`insert_rows` for several tables at once: on PostgreSQL one statement for all of them (the inserts
    before the last as data-modifying CTEs; foreign keys are checked at the end of the statement, so a row may
    reference one inserted by an earlier table of ``writes``), elsewhere one executemany per table, in order.

    ``then`` (say an ``UPDATE … FROM`` a recordset; its parameters must not be named ``rows_<n>``) runs after them:
    on PostgreSQL as the main statement, every insert one of its CTEs, so that inserts and update are one
    statement and commit together even without a transaction (:func:`service.db.single_write_session`). All the
    parts see the same snapshot: ``then`` must not read the rows inserted."""
    writes = [(table, rows) for table, rows in writes if rows]
    dialect = dialect_of(db)
    if dialect.name != "postgresql" or (len(writes) < 2 and then is None) or not writes:
        for table, rows in writes:
            insert_rows(db, table, rows)
        if then is not None:
            db.execute(*then)
        return
    spec, params = [], {}
    for i, (table, rows) in enumerate(writes):
        names, full = with_defaults(table, rows)
        spec.append((table, names))
        params[f"rows_{i}"] = recordset_json(table, full, dialect)
    statement, then_params = then if then is not None else (None, {})
    db.execute(_recordset_inserts(tuple(spec), statement), {**params, **then_params})


def insert_rows(db: Session | Connection, table: Table, rows: Sequence[Mapping[str, Any]]) -> None:
    """Insert ``rows`` into ``table``: one recordset INSERT on PostgreSQL, an executemany elsewhere."""
    if not rows:
        return
    dialect = dialect_of(db)
    if dialect.name != "postgresql":
        db.execute(insert(table), list(rows))
        return
    names, full = with_defaults(table, rows)
    db.execute(_recordset_insert(table, names), {"rows": recordset_json(table, full, dialect)})
