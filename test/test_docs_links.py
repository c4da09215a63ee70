"""Every relative link in the README, CONTRIBUTING, bench/ and docs/ names a file and anchor."""
import pathlib
import re

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
PAGES = [REPO / 'README.md', REPO / 'CONTRIBUTING.md', REPO / 'bench' / 'README.md',
         *sorted((REPO / 'docs').glob('*.md'))]
FENCE = re.compile(r'^```.*?^```', re.S | re.M)


def heading_anchors(page: pathlib.Path) -> set[str]:
    """Return the anchors GitHub gives the headings of ``page`` (repeats get -1, -2, ...).

    An ``<a id="...">`` kept where a heading was renamed counts too.
    """
    anchors = set(re.findall(r'<a id="([^"]+)"></a>', FENCE.sub('', page.read_text())))
    seen: dict[str, int] = {}
    for match in re.finditer(r'^#{1,6}\s+(.+)$', FENCE.sub('', page.read_text()), re.M):
        anchor = re.sub(r'[^\w\- ]', '', match.group(1).strip().lower()).replace(' ', '-')
        repeats = seen.get(anchor, 0)
        seen[anchor] = repeats + 1
        anchors.add(anchor if repeats == 0 else f'{anchor}-{repeats}')
    return anchors


def test_anchor_rule_matches_github() -> None:
    page = REPO / 'docs' / 'results.md'
    assert 'fig-6-and-7-on-egg-how-magclasher-and-ddpgher-move' in heading_anchors(page)
    assert 'at-the-papers-budget-four-workers' in heading_anchors(page)
    assert 'the-campaign' in heading_anchors(page)
    assert 'beyond-the-paper-training-with-broken-fingers-issue-18' in heading_anchors(page)


def test_every_page_is_checked() -> None:
    pages = {REPO / 'README.md', *REPO.glob('*.md'), *(REPO / 'docs').glob('*.md'),
             *(REPO / 'bench').glob('*.md')}
    assert pages <= set(PAGES), sorted(str(p) for p in pages - set(PAGES))


@pytest.mark.parametrize('page', PAGES, ids=[str(page.relative_to(REPO)) for page in PAGES])
def test_relative_links_resolve(page: pathlib.Path) -> None:
    broken = []
    for target in re.findall(r'\]\(([^)\s]+)\)', FENCE.sub('', page.read_text())):
        if re.match(r'[a-z]+:', target):
            continue  # http(s), mailto: not checked offline
        path, _, anchor = target.partition('#')
        destination = (page.parent / path).resolve() if path else page
        if not destination.exists():
            broken.append(f'{target}: no such file')
        elif anchor and destination.suffix == '.md' and anchor not in heading_anchors(
                destination):
            broken.append(f'{target}: no heading with that anchor')
    assert not broken, f'{page.relative_to(REPO)}: ' + '; '.join(broken)
