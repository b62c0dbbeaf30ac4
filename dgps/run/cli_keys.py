"""Command-line keys checked against the typed schema (`dgps.config.Config`) and conf/'s config
groups before Hydra composes anything: a typo is a ConfigError naming the nearest valid keys
(`check_overrides`, `suggest_keys`, `suggest_options`), used by `dgps.train.cli`.
"""
from __future__ import annotations

import difflib
import typing
from dataclasses import dataclass, is_dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

from dgps.config import CONF_DIR, Config, ConfigError
MAX_SUGGESTIONS = 3


@dataclass(frozen=True)
class UnknownKey:
    """Where a dotted key leaves the schema: `known` segments resolved ('task', 'cost'), `name` is
    the first one that names no field ('w44'), `rest` follows it, `choices` are the names valid there."""
    known: tuple[str, ...]
    name: str
    rest: tuple[str, ...]
    choices: tuple[str, ...]

    def level(self) -> str:
        """The dotted path of the level the bad segment is at ('task.cost'; '' at the top)."""
        return ".".join(self.known)


def _strip_optional(tp: Any) -> Any:
    """Optional[X] -> X (the schema's optional fields hold the same structure as X)."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) is typing.Union and len(args) == 1:
        return args[0]
    return tp


def _schema_fields(tp: Any) -> Optional[dict[str, Any]]:
    """A schema dataclass's field names -> their types; None for a leaf (a value, not a section)."""
    tp = _strip_optional(tp)
    if is_dataclass(tp):
        return typing.get_type_hints(tp)  # the annotations are strings (from __future__ import annotations)
    return None


def _list_element(tp: Any) -> Any:
    """list[X] -> X; None when tp is no list."""
    tp = _strip_optional(tp)
    return typing.get_args(tp)[0] if typing.get_origin(tp) is list else None


def find_unknown_key(key: str, groups: Iterable[str] = ()) -> Optional[UnknownKey]:
    """Walk the dotted `key` ('task.cost.w4', 'task.train.0.q0') through the `Config` schema; the
    first segment that names no field, or None when the key exists. Below a leaf, or a list index
    that is not a number, is left to OmegaConf, which reports those itself (None). `groups`: the
    config groups (conf/<group>/), offered as top-level choices for a one-segment key."""
    segments = key.split(".")
    tp: Any = Config
    for i, segment in enumerate(segments):
        element = _list_element(tp)
        if element is not None:  # a list field ('task.train'): the segment is an index
            if not segment.isdigit():
                return None
            tp = element
            continue
        fields = _schema_fields(tp)
        if fields is None:
            return None
        if segment not in fields:
            choices = [*fields, *(g for g in groups if g not in fields)] if len(segments) == 1 else list(fields)
            return UnknownKey(tuple(segments[:i]), segment, tuple(segments[i + 1:]), tuple(choices))
        tp = fields[segment]
    return None


def _corrected_key(unknown: UnknownKey, match: str) -> str:
    """The key with its bad segment replaced by `match`, keeping the rest when the result exists
    ('tsk.cost.w4' -> 'task.cost.w4'), else only up to the corrected segment ('task')."""
    full = ".".join([*unknown.known, match, *unknown.rest])
    if unknown.rest and find_unknown_key(full) is not None:
        return ".".join([*unknown.known, match])
    return full


def suggest_keys(key: str, groups: Iterable[str] = ()) -> list[str]:
    """The valid keys nearest to an unknown dotted `key`, best first ('iteratons' -> ['iterations'],
    'algo.base_kl_stp' -> ['algo.base_kl_step']); [] when the key exists or nothing is close."""
    unknown = find_unknown_key(key, groups)
    if unknown is None:
        return []
    matches = difflib.get_close_matches(unknown.name, unknown.choices, n=MAX_SUGGESTIONS)
    return [_corrected_key(unknown, m) for m in matches]


def config_groups(conf_dir: Path = CONF_DIR) -> dict[str, list[str]]:
    """The config groups under conf_dir ('algo', 'task'; a nested one as 'a/b') -> their options,
    the names of their .yaml files (the only extension Hydra reads at version_base 1.2+)."""
    conf_dir = Path(conf_dir)
    groups = {}
    for d in sorted(p for p in conf_dir.rglob("*") if p.is_dir() and not p.name.startswith((".", "__"))):
        groups[d.relative_to(conf_dir).as_posix()] = sorted(f.stem for f in d.glob("*.yaml"))
    return groups


def suggest_options(group: str, option: str, conf_dir: Path = CONF_DIR) -> list[str]:
    """The options of config `group` nearest to `option`, best first ('mdgsp' -> ['mdgps', ...]);
    [] when nothing is close."""
    return difflib.get_close_matches(option, config_groups(conf_dir).get(group, []), n=MAX_SUGGESTIONS)


def _did_you_mean(names: Sequence[str]) -> str:
    """['a'] -> "did you mean 'a'?"; ['a', 'b', 'c'] -> "did you mean 'a', 'b' or 'c'?"."""
    quoted = [f"'{n}'" for n in names]
    alternatives = quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"
    return f"did you mean {alternatives}?"


def _unknown_key_error(key: str, groups: Iterable[str]) -> Optional[ConfigError]:
    """The ConfigError for a key the schema does not have; None when it has it."""
    unknown = find_unknown_key(key, groups)
    if unknown is None:
        return None
    suggestions = suggest_keys(key, groups)
    if suggestions:
        return ConfigError(f"config error: {key}: no such field; {_did_you_mean(suggestions)}")
    where = f"{unknown.level()} has" if unknown.known else "top-level keys are"
    return ConfigError(f"config error: {key}: no such field ({where}: {', '.join(unknown.choices)})")


def _choice_values(override: Any) -> list[str]:
    """The option names a config-group override picks: one element or a choice sweep ('a,b',
    choice(a,b)); [] for what we do not enumerate (globs, ranges, null), Hydra's to judge."""
    from hydra.core.override_parser.types import ChoiceSweep, QuotedString

    value = override.value()  # an element (quotes removed) or the sweep, unexpanded
    values = value.list if isinstance(value, ChoiceSweep) else [value]
    return [v.text if isinstance(v, QuotedString) else v for v in values if isinstance(v, (str, QuotedString))]


def _unknown_option_error(group: str, override: Any, options: Sequence[str]) -> Optional[ConfigError]:
    """The ConfigError for a config-group option with no conf/<group>/<option>.yaml; None when
    every option it picks exists."""
    for option in _choice_values(override):
        if option in options:
            continue
        suggestions = difflib.get_close_matches(option, options, n=MAX_SUGGESTIONS)
        hint = f"; {_did_you_mean(suggestions)}" if suggestions else ""
        return ConfigError(f"config error: {group}={option}: no such option in config group '{group}'{hint} "
                           f"(options: {', '.join(options)})")
    return None


def check_overrides(overrides: Sequence[str], conf_dir: Path = CONF_DIR) -> None:
    """Raise ConfigError for the first command-line override that sets a key the schema does not
    have ('iteratons=5') or picks a config-group option conf_dir does not hold ('algo=mdgsp'),
    naming the nearest valid ones. A run would fail on either anyway (Hydra's struct check,
    `to_typed`); this says what was meant, before Hydra composes anything.

    Left alone, for Hydra and OmegaConf to judge as before: additions ('+key', '++key') and
    deletions ('~key'), which may name new keys by design; hydra.* and hydra/...; and overrides
    Hydra cannot parse (its own message points at the syntax error)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import OverrideParseException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except OverrideParseException:
        return
    groups = config_groups(conf_dir)
    for override in parsed:
        key = override.key_or_group
        if override.type != OverrideType.CHANGE or key == "hydra" or override.is_hydra_override():
            continue
        if key in groups:
            error = _unknown_option_error(key, override, groups[key])
        else:
            error = _unknown_key_error(key, groups)
        if error is not None:
            raise error


