# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Python ``logging`` of the package, routed to a node's ROS logger (and so to ``/rosout``).

The core logs through ``logging.getLogger(__name__)`` and never configures logging
(``docs/design.md``); while a node runs, :class:`LogRoute` hands every record of the
``liteloc_ros`` loggers to the node's rclpy logger, levels mapped (DEBUG, INFO, WARNING ->
WARN, ERROR, CRITICAL -> FATAL), at the ROS logger's level. The package logger stops
propagating meanwhile, so a record is not printed twice (once by ROS, once by Python's
last-resort handler); :meth:`LogRoute.close` restores it when the last route closes.
"""

import logging
import threading
from typing import Any, Optional, Tuple

PACKAGE_LOGGER = 'liteloc_ros'

_lock = threading.Lock()
_routes = 0
_saved: Optional[Tuple[int, bool]] = None     # package logger (level, propagate) before routing

#: rclpy ``LoggingSeverity`` value -> Python level (rclpy's UNSET=0 means "inherit": INFO).
_PY_LEVELS = {0: logging.INFO, 10: logging.DEBUG, 20: logging.INFO, 30: logging.WARNING,
              40: logging.ERROR, 50: logging.CRITICAL}


class RosLogHandler(logging.Handler):
    """
    A ``logging.Handler`` that writes records to an rclpy logger.

    :param ros_logger: the node's logger (``node.get_logger()``).
    """

    def __init__(self, ros_logger: Any) -> None:
        super().__init__()
        self._ros = ros_logger
        self.setFormatter(logging.Formatter('%(name)s: %(message)s'))

    def emit(self, record: logging.LogRecord) -> None:
        """Send one record at its mapped severity."""
        try:
            text = self.format(record)
            if record.levelno >= logging.CRITICAL:
                self._ros.fatal(text)
            elif record.levelno >= logging.ERROR:
                self._ros.error(text)
            elif record.levelno >= logging.WARNING:
                self._ros.warning(text)
            elif record.levelno >= logging.INFO:
                self._ros.info(text)
            else:
                self._ros.debug(text)
        except Exception:  # noqa: B902 - logging must never raise into the caller
            self.handleError(record)


class LogRoute:
    """
    Route the package's loggers to a node's logger until :meth:`close`.

    :param ros_logger: the node's rclpy logger; its effective level sets the package
        logger's level (the most verbose of the routes open).
    """

    def __init__(self, ros_logger: Any) -> None:
        global _routes, _saved
        self.handler: Optional[RosLogHandler] = RosLogHandler(ros_logger)
        level = _PY_LEVELS.get(int(ros_logger.get_effective_level()), logging.INFO)
        logger = logging.getLogger(PACKAGE_LOGGER)
        with _lock:
            if _routes == 0:
                _saved = (logger.level, logger.propagate)
                logger.setLevel(level)
            else:
                logger.setLevel(min(logger.level or level, level))
            logger.propagate = False
            logger.addHandler(self.handler)
            _routes += 1

    def close(self) -> None:
        """Stop routing (idempotent); the last route restores level and propagation."""
        global _routes, _saved
        if self.handler is None:
            return
        logger = logging.getLogger(PACKAGE_LOGGER)
        with _lock:
            logger.removeHandler(self.handler)
            self.handler = None
            _routes -= 1
            if _routes == 0 and _saved is not None:
                logger.setLevel(_saved[0])
                logger.propagate = _saved[1]
                _saved = None
