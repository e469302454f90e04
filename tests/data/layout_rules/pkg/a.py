def _helper():
    from pkg import b  # a function-level import: still a cycle with b

    return b


class Thing:
    def _method(self):
        return 1
