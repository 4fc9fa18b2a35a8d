"""The live view: a page that draws the swarm from snapshots (docs/view.md).

``snapshot`` builds the one data format, ``replay`` reads it back from a flight's logs, ``server``
serves the page (``page.html``) and the snapshots with aiohttp in the caller's asyncio loop.
"""
