"""Robot models: MJCF generated from official robot descriptions, and scenes.

``models.generate(name_or_path, **options)`` returns the MJCF text of a robot;
``python -m models.build`` writes them to files (the form to carry to a machine without the
description packages). See :mod:`models.mjcf` for what the generation does.
"""

from models.generate import ICUB_HOME, SCENES, generate  # noqa: F401
