empty: ""
none: ~
list: []
map: {}
true_text: "true"
yes_text: "yes"
int_text: "123"
float_text: "1.5"
colon: "a: b"
dash: "- x"
hash: "#c"
tilde: "~"
null_text: "null"
trailing: "x "
leading: " x"
quote: "it's"
double: "say \"hi\""
unicode: "\u00fcn\u00efcode"
newline: "a\nb"
tab: "a\tb"
long: word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word word end
path: /a/b_c-d.e
bool: true
bool_false: false
int: -42
big: 9223372036854775807
float: 0.25
nested:
  - - 1
    - 2
  - []
  - {}
  - k:
      - 3
      - z: ~
  - plain
  - ""
deep:
  a:
    b:
      c:
        - d
  e: {}
---
- history: keep_last
  depth: 1
---
[]
---
{}
---
- a
- - b
  - - c
- d: e
  f: []
---
