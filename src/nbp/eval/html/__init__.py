"""``nbp report``: one static HTML page over results folders (:mod:`nbp.eval.html.page`).

- :mod:`~nbp.eval.html.folder`: a results folder as the page reads it (config, episodes, tables);
- :mod:`~nbp.eval.html.tables`: HTML escaping and links, the folder's tables as HTML;
- :mod:`~nbp.eval.html.pictures`: its coverage curves and the top-down pictures of replayed episodes;
- :mod:`~nbp.eval.html.page`: the page of sections, its style and self-check, and ``nbp report``.
"""

from nbp.eval.html.page import PICTURE_SCENES, register, section_name, write_report
from nbp.eval.html.pictures import picture_name, replay_episode
from nbp.eval.html.tables import markdown_to_html

__all__ = ["PICTURE_SCENES", "markdown_to_html", "picture_name", "register", "replay_episode", "section_name",
           "write_report"]
