"""A plugin that fails on import (a missing dependency), for the registry's warning test."""

import a_package_that_is_not_installed  # noqa: F401
