"""The web dashboard at ``/``: server-rendered page frames, data filled in by a little JS.

Pages carry no data themselves: the JavaScript (ES modules, no build step, shipped in this
package) reads ``/v1`` with the API key the user entered, kept in ``sessionStorage``. So
the pages work the same with and without ``BCSERVE_API_KEYS``.
"""
