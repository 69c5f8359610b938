"""Sessions: MCAP files in ``state_dir/sessions/`` and a JSON index beside each.

A session is one MCAP file, or several parts when split by duration or size, plus
``<id>.json`` that the ``daqctl sessions`` commands read without the daemon. One
module per job:

* :mod:`.index`: names, ids and the index (list, find, write);
* :mod:`.lock`: the state lock (one daemon per sessions directory);
* :mod:`.writer`: the MCAP writer (channels, split parts, crash-safe chunks);
* :mod:`.recover`: a cut-off or damaged file made complete again.

Reading is not here: every MCAP file is read by :mod:`daq.mcapfile`.
"""

from __future__ import annotations

from ..mcapfile import is_complete
from .index import (SessionError, SessionInfo, check_name, find_session, list_sessions,
                    load_info, new_session_id, write_info)
from .lock import StateLock
from .recover import RecoverResult, recover_file, recover_leftovers, reindex_recovered
from .writer import PROFILE, SessionContext, SessionWriter, SplitPolicy

__all__ = ["SessionError", "SessionInfo", "StateLock", "SplitPolicy", "SessionContext",
           "SessionWriter", "RecoverResult", "check_name", "new_session_id", "list_sessions",
           "load_info", "find_session", "write_info", "recover_file", "recover_leftovers",
           "reindex_recovered",
           "is_complete", "PROFILE"]
