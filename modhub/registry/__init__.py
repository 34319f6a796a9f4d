"""Where artifacts live: refs, the content-addressed blob store and the SQL registry. Stores and
resolves; never trains.
"""
