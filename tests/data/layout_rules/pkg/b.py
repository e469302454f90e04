from pkg.a import Thing, _helper


def use():
    return _helper(), Thing()._method()
