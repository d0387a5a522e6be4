"""The web dashboard served from the fleet's process (:mod:`controller.web.server`) and what it
streams (:mod:`controller.web.feed`); its page is package data under ``static/``."""
