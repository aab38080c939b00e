<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-5.047534" y="-141.225442" z="53.630673" active="1" name="chin"/>
 <point x="-23.292879" y="-92.950715" z="73.219349" active="1" name="mouth_left"/>
 <point x="33.465897" y="-104.922229" z="60.762495" active="1" name="mouth_right"/>
 <point x="15.432195" y="-72.024191" z="97.005372" active="1" name="nose_tip"/>
 <point x="-28.627033" y="-9.670119" z="68.054569" active="1" name="left_eye_left"/>
 <point x="1.782282" y="-20.954949" z="78.645692" active="1" name="left_eye_right"/>
 <point x="23.505060" y="-22.691286" z="86.373986" active="1" name="nose_bridge"/>
 <point x="35.787016" y="-27.810430" z="73.700229" active="1" name="right_eye_left"/>
 <point x="65.001261" y="-26.484194" z="50.098842" active="1" name="right_eye_right"/>
</PickedPoints>
